"""The model file ``model.pt``: what ``gdna train`` writes and every inference command reads.

One ``torch.save`` dict of plain data, read with ``torch.load(..., weights_only=True)``:
``kind`` "gdna-model", ``format_version``, ``config`` (Config as a dict), ``state_dict``,
``latent_gaussian`` {z_shape, z_detail: {mean (Z,), std (Z,)}} (the per-dimension Gaussian,
``gdna eval generation --prior diagonal``), ``latent_prior`` {z_shape, z_detail: {kind "pca-gaussian",
mean (Z,), basis (K, Z), scale (K,)}} (version 2 on: the full-covariance Gaussian in the span of the
training codes that sampling draws from; :mod:`gdna_cli.model.prior`), ``train_latents``
{z_shape (S, Z), z_detail (S, Z)}, ``train_betas`` (S, 6), ``train_ids`` (S,), ``rig``,
``bone_names`` (J,), ``body_model`` ("anny <version>").

Version 3 on, a model may carry the detail stage's normal network (``gdna train --stage detail`` writes
such a file as RUN/model.pt: :func:`gdna_cli.formats.detailfile.merge_detail`): ``detail`` {``config``
(the DetailConfig dict that sizes the normal network), ``state_dict`` (the normal network's),
``coarse_model_sha256`` (the stage-one model file it was trained on), ``train_ids`` (the detail run's
scans)}; then ``state_dict["z_detail.weight"]`` and
``train_latents["z_detail"]`` hold the learned detail codes (rows of scans the detail run did not see: their
mean), and ``latent_gaussian["z_detail"]`` and ``latent_prior["z_detail"]`` are the detail file's priors over
its codes. The top-level ``config``'s ``detail`` table is the detail run's. Without ``detail`` (stage one)
the z_detail entries are stage one's untrained codes.

Version 1 files (no ``latent_prior``) still load: their prior is computed from ``train_latents`` at
load time, exactly as a version 2 file stores it (the decomposition of 16 x 64 codes takes
under a millisecond, and it is what makes such a model sample people; see the default model's README).
Version 1 and 2 files have no detail network.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from gdna_cli.errors import GdnaError
from gdna_cli.fileio import atomic_output, load_torch_state

MODEL_KIND = "gdna-model"
MODEL_FORMAT_VERSION = 3  # 2: adds latent_prior; 3: the optional detail network
READABLE_FORMAT_VERSIONS = (1, 2, 3)


@dataclasses.dataclass
class DetailNetwork:
    """The detail stage's part of a model file: the normal network (eval mode) and what it was trained on."""

    normal_net: torch.nn.Module
    config: object  # DetailConfig
    coarse_model_sha256: str
    train_ids: list[str]


@dataclasses.dataclass
class ModelFile:
    """A loaded model file: the network (eval mode) and its metadata."""

    model: torch.nn.Module
    config: object
    latent_gaussian: dict
    train_latents: dict
    train_betas: torch.Tensor
    train_ids: list[str]
    rig: str
    bone_names: list[str]
    body_model: str
    path: Path
    # {z_shape, z_detail: pca-gaussian dicts}; None: computed from train_latents (a version 1 file).
    latent_prior: dict | None = None
    detail: DetailNetwork | None = None  # version 3 files written by the detail stage
    _mixture: dict | None = dataclasses.field(default=None, init=False, repr=False)  # prior("mixture"), built once

    @property
    def has_detail(self) -> bool:
        return self.detail is not None

    def __post_init__(self) -> None:
        if self.latent_prior is None:
            self.latent_prior = latent_priors(self.train_latents)

    def prior(self, kind: str = "pca") -> dict:
        """{z_shape, z_detail} of the prior named ``kind``: "pca" (latent_prior), "mixture" (kernels around the
        training codes in the same span, computed from train_latents) or "diagonal" (latent_gaussian)."""
        check_prior(kind)
        if kind == "mixture":
            if self._mixture is None:
                self._mixture = self._code_mixture()
            return self._mixture
        return self.latent_prior if kind == "pca" else self.latent_gaussian

    def _code_mixture(self) -> dict:
        """{z_shape, z_detail: model.prior.code_mixture} over the codes that latent_prior was fitted on: every
        training code, but for a detail network's z_detail only the rows of the scans it was trained on (the
        others hold the mean)."""
        from gdna_cli.model.prior import code_mixture

        codes = dict(self.train_latents)
        if self.detail is not None:
            seen = set(self.detail.train_ids)
            codes["z_detail"] = codes["z_detail"][[i for i, scan in enumerate(self.train_ids) if scan in seen]]
        return {name: code_mixture(self.latent_prior[name], codes[name]) for name in ("z_shape", "z_detail")}


# The latent priors a model file offers: "pca", the default (model.prior), "mixture" (model.prior's
# code_mixture_from_codes) and the per-dimension "diagonal".
LATENT_PRIORS = ("pca", "mixture", "diagonal")


def check_prior(kind: str) -> str:
    """``kind`` if it names one of LATENT_PRIORS; otherwise a GdnaError naming the choices."""
    if kind not in LATENT_PRIORS:
        raise GdnaError(f"--prior {kind!r}: choose {', '.join(LATENT_PRIORS)}")
    return kind


DEFAULT_MODEL_NAME = "default.pt"  # shipped in gdna_cli/assets/models/ (see its README.md)


def default_model_path() -> Path | None:
    """The model shipped with the package, or None when this install has none."""
    from importlib.resources import files

    path = Path(str(files("gdna_cli") / "assets" / "models" / DEFAULT_MODEL_NAME))
    return path if path.is_file() else None


def fit_latent_gaussian(codes: torch.Tensor) -> dict:
    """Diagonal Gaussian over the learned codes (reference: sampling draws from it). codes: (S, Z)."""
    return {"mean": codes.mean(0), "std": codes.std(0, unbiased=codes.shape[0] > 1)}


def latent_priors(train_latents: dict) -> dict:
    """{z_shape, z_detail: latent_prior_from_codes(codes)} of a model file's training codes."""
    from gdna_cli.model.prior import latent_prior_from_codes

    return {name: latent_prior_from_codes(train_latents[name]) for name in ("z_shape", "z_detail")}


def write_model_file(path: Path, core, config, bone_names, train_betas: torch.Tensor, ids: list[str]) -> None:
    from gdna_cli.body import RIG, anny_version

    state = {
        "kind": MODEL_KIND,
        "format_version": MODEL_FORMAT_VERSION,
        "config": config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in core.state_dict().items()},
        "latent_gaussian": {
            "z_shape": fit_latent_gaussian(core.z_shape.weight.detach().cpu()),
            "z_detail": fit_latent_gaussian(core.z_detail.weight.detach().cpu()),
        },
        "train_latents": {"z_shape": core.z_shape.weight.detach().cpu().clone(),
                          "z_detail": core.z_detail.weight.detach().cpu().clone()},
        "latent_prior": latent_priors({"z_shape": core.z_shape.weight, "z_detail": core.z_detail.weight}),
        "train_betas": train_betas.detach().cpu().clone(),
        "train_ids": list(ids),
        "rig": RIG,
        "bone_names": list(bone_names),
        "body_model": f"anny {anny_version()}",
    }
    with atomic_output(path) as tmp:
        torch.save(state, tmp)


def load_model_file(path: Path | str, device: str | torch.device = "cpu") -> ModelFile:
    """Read and build a model file safely; one-line GdnaError when it is missing, corrupt, foreign or of another version."""
    from gdna_cli.config import Config, ConfigError
    from gdna_cli.model.fields import GDNAModel

    path = Path(path)
    if path.is_dir():
        raise GdnaError(f"{path}: is a folder, expected a model file (RUN/model.pt)")
    if not path.is_file():
        raise GdnaError(f"{path}: no such model file")
    state = load_torch_state(path, "model file")
    if not isinstance(state, dict) or state.get("kind") != MODEL_KIND:
        raise GdnaError(f"{path}: not a gdna-cli model file")
    version = state.get("format_version")
    if version not in READABLE_FORMAT_VERSIONS:
        raise GdnaError(f"{path}: model format version {version!r}; this gdna-cli reads versions "
                        f"{', '.join(str(v) for v in READABLE_FORMAT_VERSIONS)}")
    try:
        config = Config.from_dict(state["config"])
        sd = state["state_dict"]
        num_latents, _ = state["train_latents"]["z_shape"].shape
        num_betas = state["train_betas"].shape[1]
        bone_names = list(state["bone_names"])
        model = GDNAModel(config.model, len(bone_names), num_betas, num_latents, tuple(bone_names))
        model.load_state_dict(sd)
        for name in ("z_shape", "z_detail"):
            width = state["train_latents"][name].shape[1]
            for stat in ("mean", "std"):
                value = state["latent_gaussian"][name][stat]
                if not isinstance(value, torch.Tensor) or value.shape != (width,) or not torch.isfinite(value).all():
                    raise ValueError(f"latent_gaussian {name} {stat} must be {width} finite values")
        train_ids = [str(i) for i in state["train_ids"]]
        rig, body_model = str(state["rig"]), state["body_model"]
        prior = None
        if version >= 2:
            from gdna_cli.model.prior import check_latent_prior

            prior = state["latent_prior"]
            for name in ("z_shape", "z_detail"):
                check_latent_prior(prior[name], state["train_latents"][name].shape[1])
        detail = _load_detail(state["detail"], config, device) if version >= 3 and state.get("detail") is not None else None
    except (KeyError, ValueError, RuntimeError, TypeError, ConfigError) as exc:
        raise GdnaError(f"{path}: a damaged gdna model file ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})") from None
    model.eval().to(device)
    return ModelFile(model, config, state["latent_gaussian"], state["train_latents"], state["train_betas"],
                     train_ids, rig, bone_names, body_model, path, prior, detail)


def _load_detail(entry: dict, config, device) -> DetailNetwork:
    """The ``detail`` entry of a version 3 file as a :class:`DetailNetwork` (ValueError etc. when damaged)."""
    from gdna_cli.config import Config
    from gdna_cli.model.nets.normals import make_normal_net

    if not isinstance(entry, dict) or not isinstance(entry.get("config"), dict):
        raise ValueError("detail must be a table with the normal network's config")
    detail_config = Config.from_dict({"detail": entry["config"]}).detail
    net = make_normal_net(config.model, detail_config)
    net.load_state_dict(entry["state_dict"])
    return DetailNetwork(net.eval().to(device), detail_config, str(entry["coarse_model_sha256"]),
                         [str(i) for i in entry["train_ids"]])
