"""The detail file ``detail.pt``: what ``gdna train --stage detail`` writes next to a stage-one model file.

One ``torch.save`` dict of plain data, read with ``torch.load(..., weights_only=True)``:
``kind`` "gdna-detail", ``format_version``, ``config`` (the Config of the detail run, as a dict; its
``detail`` table sizes the normal network), ``coarse_model_sha256`` (the stage-one model file it was trained
on), ``train_ids`` (S,), ``normal_net`` (the normal network's state dict), ``z_detail`` (S, Z) the learned
detail codes, ``latent_gaussian`` {mean (Z,), std (Z,)} and ``latent_prior`` (the PCA Gaussian of
:mod:`gdna_cli.model.prior`) over them.

:func:`merge_detail` writes the stage-one model file with this file's network and codes (model format version
3, :mod:`gdna_cli.formats.modelfile`): ``detail`` {config: DetailConfig dict, state_dict: this file's
``normal_net``, coarse_model_sha256, train_ids}; ``state_dict["z_detail.weight"]``, ``train_latents["z_detail"]``,
``latent_gaussian["z_detail"]`` and ``latent_prior["z_detail"]`` taken from this file. ``gdna train --stage
detail`` calls it at its end (RUN/model.pt).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from gdna_cli.errors import GdnaError
from gdna_cli.fileio import atomic_output, load_torch_state

DETAIL_KIND = "gdna-detail"
DETAIL_FORMAT_VERSION = 1


@dataclasses.dataclass
class DetailFile:
    """A loaded detail file: the normal network (eval mode), the codes and their priors."""

    normal_net: torch.nn.Module
    z_detail: torch.Tensor
    config: object
    coarse_model_sha256: str
    train_ids: list[str]
    latent_gaussian: dict
    latent_prior: dict
    path: Path


def write_detail_file(path: Path, normal_net: torch.nn.Module, z_detail: torch.Tensor, config, coarse_sha256: str,
                      ids: list[str]) -> None:
    from gdna_cli.formats.modelfile import fit_latent_gaussian
    from gdna_cli.model.prior import latent_prior_from_codes

    codes = z_detail.detach().cpu().clone()
    state = {
        "kind": DETAIL_KIND,
        "format_version": DETAIL_FORMAT_VERSION,
        "config": config.to_dict(),
        "coarse_model_sha256": str(coarse_sha256),
        "train_ids": list(ids),
        "normal_net": {k: v.detach().cpu() for k, v in normal_net.state_dict().items()},
        "z_detail": codes,
        "latent_gaussian": fit_latent_gaussian(codes),
        "latent_prior": latent_prior_from_codes(codes),
    }
    with atomic_output(path) as tmp:
        torch.save(state, tmp)


def load_detail_file(path: Path | str, device: str | torch.device = "cpu") -> DetailFile:
    """Read a detail file; one-line GdnaError when it is missing, corrupt, foreign or of another version."""
    from gdna_cli.config import Config, ConfigError
    from gdna_cli.model.nets.normals import make_normal_net

    path = Path(path)
    if not path.is_file():
        raise GdnaError(f"{path}: no such detail file")
    state = load_torch_state(path, "detail file")
    if not isinstance(state, dict) or state.get("kind") != DETAIL_KIND:
        raise GdnaError(f"{path}: not a gdna-cli detail file")
    if state.get("format_version") != DETAIL_FORMAT_VERSION:
        raise GdnaError(f"{path}: detail format version {state.get('format_version')!r}; this gdna-cli reads "
                        f"{DETAIL_FORMAT_VERSION}")
    try:
        config = Config.from_dict(state["config"])
        net = make_normal_net(config.model, config.detail)
        net.load_state_dict(state["normal_net"])
        z = state["z_detail"]
        ids = [str(i) for i in state["train_ids"]]
        if not isinstance(z, torch.Tensor) or z.shape != (len(ids), config.model.z_detail_dim):
            raise ValueError(f"z_detail must be ({len(ids)}, {config.model.z_detail_dim})")
    except (KeyError, ValueError, RuntimeError, TypeError, ConfigError) as exc:
        raise GdnaError(f"{path}: a damaged gdna detail file ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})") from None
    return DetailFile(net.eval().to(device), z.to(device), config, str(state["coarse_model_sha256"]), ids,
                      state["latent_gaussian"], state["latent_prior"], path)


def merge_detail(model_path: Path | str, detail_path: Path | str, out_path: Path | str) -> Path:
    """Write ``out_path``: the stage-one model file ``model_path`` with the detail file ``detail_path``'s normal
    network and codes (format version 3, see :mod:`gdna_cli.formats.modelfile`). One-line GdnaError when the
    detail file was trained on another model file (its ``coarse_model_sha256``), when the model has a detail
    network already, or when either file is not what it claims. Writes atomically; returns ``out_path``.
    """
    from gdna_cli.fileio import file_sha256
    from gdna_cli.formats.modelfile import MODEL_FORMAT_VERSION, load_model_file

    model_path, detail_path, out_path = Path(model_path), Path(detail_path), Path(out_path)
    modelfile = load_model_file(model_path)  # checks the whole file
    if modelfile.has_detail:
        raise GdnaError(f"{model_path}: has a detail network already; give the stage-one model file it was made from")
    detail = load_detail_file(detail_path)
    sha = file_sha256(model_path)
    if detail.coarse_model_sha256 != sha:
        raise GdnaError(f"{detail_path}: was trained on another stage-one model (sha256 {detail.coarse_model_sha256[:16]}), "
                        f"not {model_path} (sha256 {sha[:16]})")
    if detail.config.model != modelfile.config.model:
        raise GdnaError(f"{detail_path}: its model config differs from {model_path}'s")
    rows = {scan: row for row, scan in enumerate(modelfile.train_ids)}
    missing = [i for i in detail.train_ids if i not in rows]
    if missing:
        raise GdnaError(f"{detail_path}: scan {missing[0]!r} is not one of {model_path}'s training scans")
    state = load_torch_state(model_path, "model file")
    codes = detail.z_detail.detach().cpu().float()
    table = codes.mean(0, keepdim=True).expand(len(modelfile.train_ids), -1).clone()
    table[torch.tensor([rows[i] for i in detail.train_ids], dtype=torch.long)] = codes
    config = dict(state["config"])
    config["detail"] = dataclasses.asdict(detail.config.detail)
    state.update(
        format_version=MODEL_FORMAT_VERSION,
        config=config,
        state_dict={**state["state_dict"], "z_detail.weight": table},
        train_latents={**state["train_latents"], "z_detail": table.clone()},
        latent_gaussian={**state["latent_gaussian"], "z_detail": detail.latent_gaussian},
        latent_prior={**modelfile.latent_prior, "z_detail": detail.latent_prior},  # stored, or computed (version 1)
        detail={"config": dataclasses.asdict(detail.config.detail),
                "state_dict": {k: v.detach().cpu() for k, v in detail.normal_net.state_dict().items()},
                "coarse_model_sha256": sha, "train_ids": list(detail.train_ids)},
    )
    with atomic_output(out_path) as tmp:
        torch.save(state, tmp)
    return out_path
