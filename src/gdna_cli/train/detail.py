"""``gdna train --stage detail``: stage two, the detailed normal network trained adversarially on normal maps.

The coarse networks of a stage-one model file are frozen. Only ``z_detail`` (one per training scan,
auto-decoded, starting at zero) and the normal network train, with a discriminator beside them:

  per step, a batch of scans, one random view each (reference: batch 8):
  - predicted normal map: the normal network at the view's cached canonical pixel correspondences
    (train.correspondences), skinned to posed space with the cached inverse-transpose blended rotation,
    turned into camera space; background 0;
  - real normal map: the scan's cached map of that view (same camera) at the detail resolution;
  - with ``detail.shared_mask`` both keep only the pixels both silhouettes cover (ours);
  - discriminator: logistic loss on real vs predicted maps + lazy R1 on real maps every ``r1_interval`` steps;
  - generator: w_gan x non-saturating GAN + w_normal x (1 - cos) at the scan's surface points (their cached
    correspondences) + w_latent x |z_detail|^2. ``detail.adversarial = False`` drops the GAN (the ablation).

Files of a run (RUN): checkpoint.pt (every train.checkpoint_seconds and at the end; ``--resume`` continues
bit-exactly), log.jsonl, loss.png, correspondences/<id>.npz, detail.pt (formats.detailfile), model.pt (the
stage-one model file with the detail network, format version 3: what ``gdna sample --model`` takes;
formats.detailfile.merge_detail), metrics.json and preview.png (real, coarse and detailed maps of a few training
views). Under ``torchrun`` every rank takes its share of the batch and gradients are averaged; only rank 0 writes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from gdna_cli.config import Config
from gdna_cli.errors import GdnaError
from gdna_cli.fileio import atomic_output, ensure_output_dir, file_sha256, load_torch_state
from gdna_cli.model.nets.discriminator import make_discriminator
from gdna_cli.model.nets.normals import make_normal_net, posed_normals
from gdna_cli.train.adversarial import (
    cosine_loss,
    discriminator_loss,
    generator_loss,
    latent_l2,
    lazy_r1_weight,
    r1_penalty,
)
from gdna_cli.train.correspondences import ScanCorrespondences
from gdna_cli.train.stopping import stop_on_signals

CHECKPOINT_KIND = "gdna-detail-checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"
LOG_NAME = "log.jsonl"
DETAIL_FILE_NAME = "detail.pt"
MODEL_FILE_NAME = "model.pt"  # the stage-one model with the detail network (formats.detailfile.merge_detail)
# The loss plot's curves (log.jsonl keys).
CURVES = ("total", "normal", "gan", "latent", "d_loss", "r1", "angle_deg")
# Training views shown in preview.png (rows: real, coarse, detail).
PREVIEW_VIEWS = 4
DETAIL_SCANS_STREAM = 4049  # the random stream of the max_scans draw (apart from every other draw of the seed)


class DetailNetworks(nn.Module):
    """What the detail stage trains: the normal network and the detail codes (S, Z), starting at zero (reference)."""

    def __init__(self, config: Config, num_scans: int):
        super().__init__()
        self.normal_net = make_normal_net(config.model, config.detail)
        self.z_detail = nn.Embedding(num_scans, config.model.z_detail_dim)
        nn.init.zeros_(self.z_detail.weight)


@dataclasses.dataclass
class FrozenInputs:
    """The frozen occupancy network at one scan's cached canonical points, computed once: the size-neutral points
    pixel_neutral (P, 3), surface_neutral (Q, 3) and the features f pixel_features (P, F), surface_features (Q, F)
    (stored in FEATURE_DTYPE)."""

    pixel_neutral: torch.Tensor
    pixel_features: torch.Tensor
    surface_neutral: torch.Tensor
    surface_features: torch.Tensor


# Ours: cached features are kept in half precision (half the memory; the normal network reads them in float32).
FEATURE_DTYPE = torch.float16
# Points per occupancy-network call when caching features.
FEATURE_CHUNK = 32768


def frozen_inputs(core, corr: ScanCorrespondences, betas: torch.Tensor, volume: torch.Tensor) -> FrozenInputs:
    """The occupancy network's size-neutral points and features at a scan's cached points. betas (1, 6); volume (1, ...)."""

    def query(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        neutral, features = [], []
        with torch.no_grad():
            for s in range(0, len(x), FEATURE_CHUNK):
                q = core.canonical_query(x[s:s + FEATURE_CHUNK][None], betas, volume)
                neutral.append(q.neutral[0])
                features.append(q.features[0].to(FEATURE_DTYPE))
        if not neutral:
            return x.new_zeros(0, 3), x.new_zeros(0, core.config.occupancy_width, dtype=FEATURE_DTYPE)
        return torch.cat(neutral), torch.cat(features)

    pn, pf = query(corr.pixel_canonical)
    sn, sf = query(corr.surface_canonical)
    return FrozenInputs(pn, pf, sn, sf)


@dataclasses.dataclass
class DetailData:
    """Everything a step reads, in memory, for S scans of V views at resolution R.

    betas (S, 6); volumes (S, C, D, H, W) the frozen feature volumes; correspondences (S); real (S, V, R, R, 3)
    camera-space normals and real_mask (S, V, R, R); cameras (S, V, 3, 3) camera-to-world rotations;
    surface_normals (S) of (Q, 3) the scan's posed normals at each correspondence's surface rows.
    """

    ids: list[str]
    betas: torch.Tensor
    volumes: torch.Tensor
    correspondences: list[ScanCorrespondences]
    real: torch.Tensor
    real_mask: torch.Tensor
    cameras: torch.Tensor
    surface_normals: list[torch.Tensor]
    frozen: list[FrozenInputs] | None = None  # with detail.cache_features

    @property
    def num_scans(self) -> int:
        return len(self.ids)

    @property
    def num_views(self) -> int:
        return self.real.shape[1]

    @property
    def resolution(self) -> int:
        return self.real.shape[2]


@dataclasses.dataclass(frozen=True)
class Item:
    """One sample of a batch: scan, view and the rows of its cached surface correspondences to use."""

    scan: int
    view: int
    surface: np.ndarray


# --------------------------------------------------------------------------------------
# Batches
# --------------------------------------------------------------------------------------


def epoch_order(num_scans: int, seed: int, epoch: int) -> np.ndarray:
    """The scans of an epoch in their random order (seeded by (seed, epoch) only)."""
    return np.random.default_rng([int(seed), int(epoch), 1]).permutation(num_scans)


def make_item(data: DetailData, scan: int, seed: int, epoch: int, position: int, per_step: int) -> Item:
    """Sample ``position`` of an epoch: one random view and ``per_step`` surface rows, from (seed, epoch, position) only."""
    rng = np.random.default_rng([int(seed), int(epoch), int(position), 2])
    view = int(rng.integers(data.num_views))
    q = len(data.correspondences[scan].surface_rows)
    rows = rng.choice(q, size=per_step, replace=per_step > q)
    return Item(scan, view, np.sort(rows))


def batches(data: DetailData, batch: int, seed: int, per_step: int, epoch: int, skip: int, rank: int = 0, world: int = 1):
    """(epoch, position, items of this rank) forever from batch ``skip`` of ``epoch``; incomplete batches are dropped."""
    while True:
        order = epoch_order(data.num_scans, seed, epoch)
        for position in range(len(order) // batch):
            if position < skip:
                continue
            items = [make_item(data, int(order[k]), seed, epoch, k, per_step)
                     for k in range(position * batch, (position + 1) * batch)]
            yield epoch, position, items[rank::world]
        epoch, skip = epoch + 1, 0


# --------------------------------------------------------------------------------------
# Predicted maps and the losses of one step
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class StepOutputs:
    """fake, real (B, 3, R, R) camera-space maps (background 0); mask (B, R, R) the pixels both show;
    surface_pred, surface_target (N, 3) posed normals at surface points with surface_valid (N,); codes (B, Z)."""

    fake: torch.Tensor
    real: torch.Tensor
    mask: torch.Tensor
    surface_pred: torch.Tensor
    surface_target: torch.Tensor
    surface_valid: torch.Tensor
    codes: torch.Tensor


def network_inputs(core, data: DetailData, scan: int, pixels: slice,
                   rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The size-neutral points (M, 3) and occupancy features (M, F) of a scan's cached pixels (and surface rows):
    from the cache of frozen inputs when there is one, else from the frozen occupancy network now."""
    if data.frozen is not None:
        f = data.frozen[scan]
        neutral, features = f.pixel_neutral[pixels], f.pixel_features[pixels]
        if rows is not None:
            neutral, features = torch.cat([neutral, f.surface_neutral[rows]]), torch.cat([features, f.surface_features[rows]])
        return neutral, features.float()
    c = data.correspondences[scan]
    x = c.pixel_canonical[pixels] if rows is None else torch.cat([c.pixel_canonical[pixels], c.surface_canonical[rows]])
    with torch.no_grad():
        query = core.canonical_query(x[None], data.betas[scan:scan + 1], data.volumes[scan:scan + 1])
    return query.neutral[0], query.features[0]


def canonical_normals(nets: DetailNetworks, neutral: torch.Tensor, features: torch.Tensor, coarse: torch.Tensor,
                      code: torch.Tensor) -> torch.Tensor:
    """The normal network at canonical points. neutral, coarse: (M, 3); features: (M, F); code: (Z,) -> (M, 3) unit normals."""
    return nets.normal_net(neutral, features, code.expand(len(neutral), -1), coarse)


def predicted_map(normals: torch.Tensor, index: torch.Tensor, rotation: torch.Tensor,
                  resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Posed world normals (P, 3) at flat pixels (P,) -> a camera-space map (3, R, R) (background 0) and its mask (R, R)."""
    cam = normals @ rotation  # world -> camera (row form of R^T n)
    flat = normals.new_zeros(resolution * resolution, 3).index_put((index,), cam)
    mask = torch.zeros(resolution * resolution, dtype=torch.bool, device=normals.device)
    mask[index] = True
    return flat.T.reshape(3, resolution, resolution), mask.reshape(resolution, resolution)


def step_outputs(core, nets: DetailNetworks, data: DetailData, items: list[Item], shared_mask: bool,
                 device: torch.device) -> StepOutputs:
    """The predicted and real maps and the surface normals of a batch."""
    r = data.resolution
    fakes, reals, masks, preds, targets, valids, codes = [], [], [], [], [], [], []
    for item in items:
        c = data.correspondences[item.scan]
        start, stop = int(c.view_offsets[item.view]), int(c.view_offsets[item.view + 1])
        rows = torch.from_numpy(item.surface).to(device)
        neutral, features = network_inputs(core, data, item.scan, slice(start, stop), rows)
        base = torch.cat([c.pixel_coarse[start:stop], c.surface_coarse[rows]])
        matrix = torch.cat([c.pixel_matrix[start:stop], c.surface_matrix[rows]])
        code = nets.z_detail.weight[item.scan]
        posed = posed_normals(canonical_normals(nets, neutral, features, base, code), matrix)
        p = stop - start
        fake, fake_mask = predicted_map(posed[:p], c.pixel_index[start:stop], data.cameras[item.scan, item.view], r)
        real = data.real[item.scan, item.view].permute(2, 0, 1)
        mask = fake_mask & data.real_mask[item.scan, item.view] if shared_mask else fake_mask
        real_mask = mask if shared_mask else data.real_mask[item.scan, item.view]
        fakes.append(fake * mask)
        reals.append(real * real_mask)
        masks.append(mask)
        preds.append(posed[p:])
        targets.append(data.surface_normals[item.scan][rows])
        valids.append(c.surface_valid[rows])
        codes.append(code)
    return StepOutputs(torch.stack(fakes), torch.stack(reals), torch.stack(masks), torch.cat(preds), torch.cat(targets),
                       torch.cat(valids), torch.stack(codes))


def angle_degrees(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    """Mean angle (degrees) between the unit normals of two maps (B, 3, R, R) over mask (B, R, R); nan when empty."""
    cos = (a * b).sum(1)[mask].clamp(-1, 1)
    return float(torch.rad2deg(torch.acos(cos)).mean()) if cos.numel() else math.nan


class Optimisers:
    """Adam for the detail networks (reference lr 2e-3, (0.9, 0.999)) and for the discriminator ((0, 0.99))."""

    def __init__(self, nets: DetailNetworks, disc: nn.Module | None, config: Config):
        d = config.detail
        self.g = torch.optim.Adam(nets.parameters(), lr=d.lr, betas=tuple(d.betas))
        self.d = torch.optim.Adam(disc.parameters(), lr=d.disc_lr, betas=tuple(d.disc_betas)) if disc is not None else None


def detail_step(core, nets: DetailNetworks, disc: nn.Module | None, opt: Optimisers, data: DetailData, items: list[Item],
                step: int, config: Config, device: torch.device, world: int = 1) -> dict:
    """One training step (0-based ``step``): the discriminator's, then the generator's. Returns the losses (floats)."""
    d = config.detail
    out = step_outputs(core, nets, data, items, d.shared_mask, device)
    losses: dict[str, float] = {}
    gan = out.fake.new_zeros(())
    if disc is not None:
        disc.requires_grad_(True)
        if step % d.r1_interval == 0:
            r1, real_logits = r1_penalty(disc, out.real)
            losses["r1"] = float(r1.detach())
        else:
            r1, real_logits = None, disc(out.real)
        fake_logits = disc(out.fake.detach())
        d_loss = discriminator_loss(real_logits, fake_logits)
        d_total = d_loss + (lazy_r1_weight(d.r1_gamma, d.r1_interval) * r1 if r1 is not None else 0.0)
        opt.d.zero_grad(set_to_none=True)
        d_total.backward()
        _average_gradients(disc, world)
        opt.d.step()
        disc.requires_grad_(False)
        gan = generator_loss(disc(out.fake))
        losses.update(d_loss=float(d_loss.detach()), d_real=float(real_logits.detach().mean()),
                      d_fake=float(fake_logits.detach().mean()), gan=float(gan.detach()))
    normal = cosine_loss(out.surface_pred, out.surface_target, out.surface_valid)
    latent = latent_l2(out.codes)
    total = d.w_gan * gan + d.w_normal * normal + d.w_latent * latent
    if not torch.isfinite(total):
        raise FloatingPointError(f"non-finite loss (normal {float(normal):.4g}, gan {float(gan):.4g})")
    opt.g.zero_grad(set_to_none=True)
    total.backward()
    _average_gradients(nets, world)
    torch.nn.utils.clip_grad_norm_(nets.parameters(), d.grad_clip)
    opt.g.step()
    with torch.no_grad():
        angle = angle_degrees(out.fake, out.real, out.mask)
    losses.update(total=float(total.detach()), normal=float(normal.detach()), latent=float(latent.detach()), angle_deg=angle)
    return losses


def _average_gradients(module: nn.Module, world: int) -> None:
    """Average the gradients over the ranks of a distributed run (a world of one: nothing)."""
    if world <= 1:
        return
    import torch.distributed as dist

    for p in module.parameters():
        if p.grad is not None:
            dist.all_reduce(p.grad)
            p.grad /= world


# --------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------


def checkpoint_state(config: Config, nets: DetailNetworks, disc: nn.Module | None, opt: Optimisers, *, step: int,
                     epoch: int, position: int, seconds: float, ids: list[str], coarse_sha256: str) -> dict:
    return {
        "kind": CHECKPOINT_KIND, "version": CHECKPOINT_VERSION, "config": config.to_dict(),
        "coarse_model_sha256": coarse_sha256, "ids": list(ids), "step": step, "epoch": epoch, "position": position,
        "seconds": seconds, "nets": nets.state_dict(), "optimizer": opt.g.state_dict(),
        "discriminator": disc.state_dict() if disc is not None else {},
        "disc_optimizer": opt.d.state_dict() if opt.d is not None else {},
        "rng": {"torch": torch.get_rng_state()},
    }


def load_detail_checkpoint(path: Path) -> dict:
    """A detail checkpoint, checked field by field; one-line GdnaError when missing, unreadable, foreign or damaged."""
    from gdna_cli.train.checkpoints import _is_count, _tensor_dict

    if not path.exists():
        raise GdnaError(f"{path}: no checkpoint to resume from")
    state = load_torch_state(path, "checkpoint")
    if not isinstance(state, dict) or state.get("kind") != CHECKPOINT_KIND or state.get("version") != CHECKPOINT_VERSION:
        raise GdnaError(f"{path}: not a gdna-cli detail-stage checkpoint (or from another version)")
    problem = None
    if not all(_is_count(state.get(k)) for k in ("step", "epoch", "position")):
        problem = "step, epoch and position must be counts >= 0"
    elif not isinstance(state.get("seconds"), (int, float)) or not math.isfinite(state["seconds"]) or state["seconds"] < 0:
        problem = "seconds must be a finite time >= 0"
    elif not isinstance(state.get("ids"), list) or not isinstance(state.get("config"), dict):
        problem = "ids or config missing"
    elif not _tensor_dict(state.get("nets")) or not _tensor_dict(state.get("discriminator")):
        problem = "weights must be state dicts of tensors"
    elif not isinstance(state.get("optimizer"), dict) or not isinstance(state.get("disc_optimizer"), dict):
        problem = "optimiser states missing"
    elif not isinstance(state.get("rng"), dict) or not isinstance(state["rng"].get("torch"), torch.Tensor):
        problem = "rng state missing"
    if problem:
        raise GdnaError(f"{path}: damaged checkpoint ({problem}); nothing of the run was changed")
    return state


def open_detail_run(out_dir: Path, config: Config, resume: bool, coarse_sha256: str) -> dict | None:
    path = out_dir / CHECKPOINT_NAME
    state = load_detail_checkpoint(path) if resume else None
    if state is not None and _with_detail_defaults(state["config"]) != config.to_dict():
        raise GdnaError(f"{path}: was trained with another config; resume with the same --config (and --no-adversarial)")
    if state is not None and state["coarse_model_sha256"] != coarse_sha256:
        raise GdnaError(f"{path}: was trained on another stage-one model than this --model")
    if not resume and path.exists():
        raise GdnaError(f"{out_dir}: holds a run already; pass --resume to continue it or choose another --out")
    return state


def _with_detail_defaults(saved: dict) -> dict:
    """A checkpoint's config with the [detail] fields added since it was written at the values the run used: their
    defaults, or the legacy value of config.DETAIL_LEGACY where the default has changed since."""
    from gdna_cli.config import DETAIL_LEGACY, DetailConfig

    return {**saved, "detail": {**dataclasses.asdict(DetailConfig()), **DETAIL_LEGACY, **saved.get("detail", {})}}


# --------------------------------------------------------------------------------------
# Building the data
# --------------------------------------------------------------------------------------


def detail_scans(dataset, max_scans: int, seed: int):
    """The training scans the detail stage uses: all of them, or ``max_scans`` drawn once from ``seed`` (kept in the
    dataset's order), so that a resumed run and its checkpoint's ids see the same ones."""
    if max_scans <= 0 or dataset.num_scans <= max_scans:
        return dataset
    pick = np.random.default_rng([seed, DETAIL_SCANS_STREAM]).choice(dataset.num_scans, max_scans, replace=False)
    return dataset.subset(sorted(int(i) for i in pick))


def coarse_rows(train_ids: list[str], ids: list[str], model_path: Path) -> list[int]:
    """The stage-one latent row of each training scan; GdnaError naming the first scan the model was not trained on."""
    where = {scan: row for row, scan in enumerate(train_ids)}
    missing = [i for i in ids if i not in where]
    if missing:
        raise GdnaError(f"{model_path}: was not trained on scan {missing[0]!r} of this dataset ({len(missing)} of "
                        f"{len(ids)} scans); train stage one on it first")
    return [where[i] for i in ids]


def build_data(core, dataset, rows: list[int], body, config: Config, run_dir: Path | None, model_sha256: str,
               device: torch.device, progress: bool, write: bool = True) -> DetailData:
    """Load or compute every scan's correspondences (writing them under RUN/correspondences when ``write``), and the real maps."""
    from gdna_cli.data.cache import npz_views, read_cache_key
    from gdna_cli.data.scans import load_scan_mesh
    from gdna_cli.progress import progress_bar
    from gdna_cli.render import camera_rotation
    from gdna_cli.train.correspondences import (
        CORRESPONDENCE_DIRNAME,
        REAL_MAP_SAMPLING,
        PosedSubject,
        compute_correspondences,
        correspondence_key,
        ray_masks,
        read_correspondences,
        real_normal_maps,
    )

    d = config.detail
    with torch.no_grad():
        rest = body.rest(dataset.betas)
        canonical = body.canonical_transforms(rest.joints)
    transforms = (dataset.bone_transforms @ torch.linalg.inv(canonical)).to(device)
    betas = dataset.betas.to(device)
    z_shape = core.z_shape.weight.detach()[torch.tensor(rows, device=device)]
    with torch.no_grad():
        volumes = torch.cat([core.features(z_shape[s:s + 1]) for s in range(len(rows))])
    folder = None if run_dir is None else run_dir / CORRESPONDENCE_DIRNAME
    corrs, reals, masks, cams, surface_normals = [], [], [], [], []
    views = config.sampling.views
    with progress_bar(progress, transient=False) as bar:
        task = bar.add_task("caching correspondences", total=dataset.num_scans * views) if bar is not None else None
        for s, entry in enumerate(dataset.entries):
            arrays = npz_views(dataset.cache_paths[entry.id])
            cached_maps = np.asarray(arrays["normal_maps"])
            key = correspondence_key(model_sha256, read_cache_key(dataset.cache_paths[entry.id]) or "", d, config.train.seed)
            path = None if folder is None else folder / f"{entry.id}.npz"
            corr = read_correspondences(path, key) if path is not None else None
            if corr is None:
                subject = PosedSubject(transforms[s:s + 1], betas[s:s + 1], z_shape[s:s + 1], volumes[s:s + 1])
                scan_vertices, _ = load_scan_mesh(entry.mesh_path)
                with torch.no_grad():
                    body_vertices = body.posed_vertices(dataset.betas[s:s + 1], dataset.rotvec[s:s + 1],
                                                        dataset.transl[s:s + 1])[0]
                near = torch.cat([torch.from_numpy(np.asarray(scan_vertices, np.float32)), body_vertices.float()]).to(device)
                # the rays: the block-averaged silhouette grown by a pixel (ray_masks), whatever real_maps is
                real_masks = real_normal_maps(cached_maps, d.resolution, *REAL_MAP_SAMPLING["box"])[1]
                corr = compute_correspondences(core, subject, near, arrays, d, config.train.seed,
                                               ray_masks(real_masks, d.shared_mask),
                                               progress=(lambda: bar.advance(task)) if bar is not None else None)
                if path is not None and write:
                    from gdna_cli.formats.params import write_npz_deterministic

                    ensure_output_dir(folder, "the correspondence folder")
                    write_npz_deterministic(path, corr.to_arrays(key))
            elif bar is not None:
                bar.advance(task, views)
            corrs.append(_to_device(corr, device))
            real, mask = real_normal_maps(cached_maps, d.resolution, *REAL_MAP_SAMPLING[d.real_maps])
            reals.append(real)
            masks.append(mask)
            cams.append(torch.from_numpy(np.stack([camera_rotation(float(y)) for y in arrays["view_yaws_deg"]])).float())
            surface_normals.append(torch.from_numpy(np.asarray(arrays["surface_normals"], np.float32)[corr.surface_rows.numpy()]))
    surface = [n.to(device) for n in surface_normals]
    frozen = ([frozen_inputs(core, c, betas[s:s + 1], volumes[s:s + 1]) for s, c in enumerate(corrs)]
              if d.cache_features else None)
    return DetailData(list(dataset.ids), betas, volumes, corrs, torch.stack(reals).to(device), torch.stack(masks).to(device),
                      torch.stack(cams).to(device), surface, frozen)


def _to_device(corr: ScanCorrespondences, device: torch.device) -> ScanCorrespondences:
    return ScanCorrespondences(**{f.name: getattr(corr, f.name).to(device) for f in dataclasses.fields(corr)})


# --------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------


def resolve_coarse_model(path: Path) -> Path:
    """A stage-one model file, or a run folder holding one (RUN/model.pt)."""
    path = Path(path)
    if path.is_dir():
        candidate = path / "model.pt"
        if not candidate.is_file():
            raise GdnaError(f"{path}: a folder without a stage-one model.pt (train stage one first, or give the file)")
        return candidate
    return path


def train_detail(data_dir: Path, out_dir: Path, config: Config, coarse_model: Path, *, max_steps: int | None = None,
                 resume: bool = False, device: str | None = None, progress: bool = True) -> dict:
    """Stage two from a stage-one model file (or its run folder). Writes the run's files (see the module docstring).

    Returns the metrics (rank 0) or {"rank", "weights_sha256"} (the other ranks of a DDP run).
    """
    from gdna_cli.body import RIG, load_body_model
    from gdna_cli.devices import choose_device
    from gdna_cli.formats.modelfile import load_model_file
    from gdna_cli.train.checkpoints import fitting, save_checkpoint, tidy_resumed_run, weights_digest
    from gdna_cli.train.ddp import main_first, setup_distributed
    from gdna_cli.train.loop import _training_scans

    dev = choose_device(device)
    torch.set_flush_denormal(True)
    dist = setup_distributed(dev)
    d = config.detail
    if config.sampling.views < 1:
        raise GdnaError("the detail stage needs the scans' normal maps: sampling views must be >= 1")
    if config.sampling.view_size % d.resolution:
        raise GdnaError(f"detail resolution {d.resolution} must divide the cached maps' {config.sampling.view_size} px")
    steps_total = max_steps if max_steps is not None else d.max_steps
    out_dir = Path(out_dir)
    model_path = resolve_coarse_model(coarse_model)
    if (out_dir / MODEL_FILE_NAME).resolve() == model_path.resolve():
        raise GdnaError(f"{out_dir}: holds the stage-one {MODEL_FILE_NAME}, which the detail stage would replace with "
                        f"the model with detail; choose another --out (e.g. {out_dir / 'detail'})")
    modelfile = load_model_file(model_path, dev)
    coarse_sha = file_sha256(model_path)
    # The networks are the stage-one model's: its model config sizes the feature f the normal network reads.
    config = dataclasses.replace(config, model=modelfile.config.model)
    state = open_detail_run(out_dir, config, resume, coarse_sha)
    core = modelfile.model.eval()
    core.requires_grad_(False)
    body = load_body_model()
    dataset = detail_scans(_training_scans(data_dir, config, body, RIG, dist, progress), d.max_scans,
                           config.train.seed)
    rows = coarse_rows(modelfile.train_ids, dataset.ids, model_path)
    if state is not None and state["ids"] != dataset.ids:
        raise GdnaError(f"{out_dir / CHECKPOINT_NAME}: was trained on other scans than {data_dir}")
    if dist.main:
        ensure_output_dir(out_dir)
    with main_first(dist):
        data = build_data(core, dataset, rows, body, config, out_dir, coarse_sha, dev, progress and dist.main,
                          write=dist.main)
    torch.manual_seed(config.train.seed)
    nets = DetailNetworks(config, data.num_scans).to(dev)
    disc = make_discriminator(d).to(dev) if d.adversarial else None
    opt = Optimisers(nets, disc, config)
    step, epoch, position, seconds = 0, 0, 0, 0.0
    ckpt_path = out_dir / CHECKPOINT_NAME
    if state is not None:
        with fitting(ckpt_path):
            nets.load_state_dict(state["nets"])
            opt.g.load_state_dict(state["optimizer"])
            if disc is not None:
                disc.load_state_dict(state["discriminator"])
                opt.d.load_state_dict(state["disc_optimizer"])
            torch.set_rng_state(state["rng"]["torch"])
        step, epoch, position, seconds = state["step"], state["epoch"], state["position"], state["seconds"]
        if dist.main:
            tidy_resumed_run(out_dir, out_dir / LOG_NAME, step)
    batch = min(d.batch_size, data.num_scans)
    if batch % dist.world:
        raise GdnaError(f"detail batch {batch} does not split over {dist.world} processes")
    batch_iter = batches(data, batch, config.train.seed, d.surface_per_step, epoch, position + 1 if state is not None else 0,
                         dist.rank, dist.world)

    def checkpoint() -> None:
        if dist.main:
            save_checkpoint(ckpt_path, checkpoint_state(config, nets, disc, opt, step=step, epoch=epoch, position=position,
                                                        seconds=seconds, ids=data.ids, coarse_sha256=coarse_sha))

    log = (out_dir / LOG_NAME).open("a") if dist.main else None
    bar = _Bar(progress and dist.main, steps_total, step)
    last_ckpt = time.perf_counter()
    with stop_on_signals() as stop:
        try:
            while stop.another_step(step, steps_total, dist):
                epoch, position, items = next(batch_iter)
                started = time.perf_counter()
                try:
                    losses = detail_step(core, nets, disc, opt, data, items, step, config, dev, dist.world)
                except FloatingPointError as exc:
                    raise GdnaError(f"training stopped at step {step + 1}: {exc}; "
                                    f"the last good checkpoint is {ckpt_path}") from None
                step += 1
                seconds += time.perf_counter() - started
                if log is not None and (step % config.train.log_every == 0 or step == steps_total):
                    record = {"step": step, "epoch": epoch, "seconds_per_step": seconds / step,
                              **{k: round(v, 6) for k, v in losses.items()}}
                    log.write(json.dumps(record) + "\n")
                    log.flush()
                bar.update(step, losses, seconds / max(step, 1))
                if time.perf_counter() - last_ckpt > config.train.checkpoint_seconds:
                    checkpoint()
                    last_ckpt = time.perf_counter()
        finally:
            bar.close()
            if log is not None:
                log.close()
        checkpoint()
    stop.raise_if_stopped(step, steps_total, ckpt_path)
    digest = weights_digest(nets)
    if not dist.main:
        return {"rank": dist.rank, "weights_sha256": digest}
    return _finish(out_dir, model_path, core, nets, data, config, coarse_sha, dev,
                   {"steps": step, "seconds_per_step": seconds / max(step, 1), "scans": data.num_scans,
                    "world_size": dist.world, "adversarial": d.adversarial, "weights_sha256": digest})


def evaluate_maps(core, nets: DetailNetworks, data: DetailData, device: torch.device, views: int | None = None) -> dict:
    """Mean angles (degrees) between real maps and predicted ones (detail and coarse normals) over shared pixels of
    every training scan and view (or the first ``views``), and the maps (real, coarse, detail) of the first views."""
    detail_sum = coarse_sum = count = 0.0
    shown = []
    with torch.no_grad():
        for s in range(data.num_scans):
            c = data.correspondences[s]
            for v in range(data.num_views if views is None else min(views, data.num_views)):
                start, stop = int(c.view_offsets[v]), int(c.view_offsets[v + 1])
                base, matrix = c.pixel_coarse[start:stop], c.pixel_matrix[start:stop]
                neutral, features = network_inputs(core, data, s, slice(start, stop))
                detail = posed_normals(canonical_normals(nets, neutral, features, base, nets.z_detail.weight[s]), matrix)
                coarse = posed_normals(base, matrix)
                rot, index = data.cameras[s, v], c.pixel_index[start:stop]
                fd, mask = predicted_map(detail, index, rot, data.resolution)
                fc, _ = predicted_map(coarse, index, rot, data.resolution)
                real = data.real[s, v].permute(2, 0, 1)
                both = mask & data.real_mask[s, v]
                n = float(both.sum())
                if n:
                    detail_sum += angle_degrees(fd[None], real[None], both[None]) * n
                    coarse_sum += angle_degrees(fc[None], real[None], both[None]) * n
                    count += n
                if v == 0 and len(shown) < PREVIEW_VIEWS:
                    shown.append((real * data.real_mask[s, v], fc * mask, fd * mask))
    return {"angle_deg_detail": detail_sum / count if count else math.nan,
            "angle_deg_coarse": coarse_sum / count if count else math.nan, "maps": shown}


def encode_map(normals: torch.Tensor) -> np.ndarray:
    """A camera-space map (3, R, R) with background 0 -> the normal-map PNG convention (R, R, 3) uint8, black background."""
    from gdna_cli.render import CHANNEL_MAX, encode_normals

    n = normals.permute(1, 2, 0).cpu().numpy()
    rgb = np.rint(encode_normals(n) * CHANNEL_MAX).astype(np.uint8)
    rgb[np.abs(n).sum(-1) == 0] = 0
    return rgb


def _finish(out_dir: Path, model_path: Path, core, nets: DetailNetworks, data: DetailData, config: Config,
            coarse_sha: str, device: torch.device, counts: dict) -> dict:
    from gdna_cli.formats.detailfile import merge_detail, write_detail_file
    from gdna_cli.render import contact_sheet, save_png
    from gdna_cli.train.plots import write_loss_plot

    write_loss_plot(out_dir / LOG_NAME, out_dir / "loss.png", curves=CURVES)
    write_detail_file(out_dir / DETAIL_FILE_NAME, nets.normal_net, nets.z_detail.weight, config, coarse_sha, data.ids)
    merge_detail(model_path, out_dir / DETAIL_FILE_NAME, out_dir / MODEL_FILE_NAME)
    nets.eval()
    result = evaluate_maps(core, nets, data, device)
    metrics = {**counts, "train_angle_deg_detail": result["angle_deg_detail"],
               "train_angle_deg_coarse": result["angle_deg_coarse"]}
    if result["maps"]:
        images, labels = [], []
        for i, (real, coarse, detail) in enumerate(result["maps"]):
            images += [encode_map(real), encode_map(coarse), encode_map(detail)]
            labels += [f"{data.ids[i]} scan", "coarse", "detail"]
        save_png(out_dir / "preview.png", contact_sheet(images, labels, columns=3))
    with atomic_output(out_dir / "metrics.json") as tmp:
        tmp.write_text(json.dumps(metrics, indent=1) + "\n")
    return metrics


class _Bar:
    """The progress bar of the detail stage (does nothing when disabled)."""

    def __init__(self, enabled: bool, total: int, start: int):
        from gdna_cli.progress import progress_bar

        self.progress = progress_bar(enabled, transient=False, info=True)
        if enabled and self.progress is not None and hasattr(self.progress, "add_task"):
            self.task = self.progress.add_task("train detail", total=total, completed=start, info="")
            self.progress.start()
        else:
            self.progress = None

    def update(self, step: int, losses: dict, seconds_per_step: float) -> None:
        if self.progress is not None:
            info = f"normal {losses['normal']:.4f} angle {losses['angle_deg']:.1f} {1 / max(seconds_per_step, 1e-9):.2f} it/s"
            self.progress.update(self.task, completed=step, info=info)

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()
