"""Typed configuration: model sizes, root finding, training schedules; presets and TOML files.

Presets:
- ``paper``: the reference sizes (gDNA/Fast-SNARF public configs, see ../shared/design/reference.md),
  for a GPU;
- ``cpu-small`` (default): sized so that stage one trains on a 2-core CPU in about two hours.

Every field notes its origin. ``load_config`` reads a preset name or a TOML file whose tables
(``[model]``, ``[train]``, ``[sampling]``, ``[detail]``) override a preset (``preset = "cpu-small"`` at the top
picks the base); unknown keys, wrong types and values outside a field's choices (its ``Literal``
type) are refused with one line.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any, Literal

import tomllib

from gdna_cli.errors import GdnaError

# The major bones whose rigid inverses start the correspondence search (reference: 9 on SMPL:
# pelvis, hips, knees, shoulders, elbows; here with the CMU names of the same joints).
MAJOR_BONES = ("Hips", "LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg", "LeftArm", "RightArm", "LeftForeArm", "RightForeArm")


class ConfigError(GdnaError):
    """A config file or preset that cannot be used."""


# The activations gdna_cli.model.nets.mlp.make_activation builds.
Activation = Literal["softplus", "relu"]


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
    """How scans are sampled and cached, and how many samples a training step draws.

    Defaults are the reference method's (gDNA; see docs/design reference.md, "Data and
    losses"). ``scale`` multiplies the three cached point counts, so a small configuration
    caches fewer points (per-step counts are not scaled).
    """

    # gDNA: 100k near-surface points per scan (surface samples plus Gaussian noise).
    near_count: int = 100_000
    # gDNA: the near-surface noise is N(0, 1 cm) per axis, in metres.
    near_sigma: float = 0.01
    # gDNA: 100k points uniform in a box around the scan.
    uniform_count: int = 100_000
    # Ours: the uniform box is the scan's bounding box grown by this much (metres) on every
    # side; gDNA samples its normalised box, about 10 cm wider than the body at our scale.
    uniform_padding: float = 0.1
    # gDNA: 100k surface points with normals per scan (fine-stage normal loss).
    surface_count: int = 100_000
    # gDNA: normal maps from 18 views, every 20 degrees about the up axis (Z). 0 renders none.
    views: int = 18
    # gDNA: 256 x 256 normal maps.
    view_size: int = 256
    # gdna_cli.render.FRAME_MARGIN: margin of the shared framing around the scan in all views.
    view_margin: float = 0.05
    # Ours: multiplies near_count, uniform_count and surface_count (1 = reference).
    scale: float = 1.0
    # gDNA: per step and scan, 2000 near-surface points ...
    near_per_step: int = 2000
    # ... and 250 uniform points.
    uniform_per_step: int = 250
    # gDNA fine stage: the cosine normal loss uses 2000 surface points per scan.
    surface_per_step: int = 2000

    def __post_init__(self) -> None:
        positive = ("near_count", "uniform_count", "surface_count", "view_size", "near_per_step",
                    "uniform_per_step", "surface_per_step")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise GdnaError(f"sampling config: {name} must be >= 1, got {getattr(self, name)}")
        for name in ("near_sigma", "scale"):
            if not float(getattr(self, name)) > 0:
                raise GdnaError(f"sampling config: {name} must be > 0, got {getattr(self, name)}")
        if self.views < 0:
            raise GdnaError(f"sampling config: views must be >= 0, got {self.views}")
        if self.uniform_padding < 0 or self.view_margin < 0:
            raise GdnaError("sampling config: uniform_padding and view_margin must be >= 0")

    def _scaled(self, count: int) -> int:
        return max(1, int(round(count * self.scale)))

    @property
    def cached_near(self) -> int:
        """Near-surface points cached per scan: round(near_count * scale)."""
        return self._scaled(self.near_count)

    @property
    def cached_uniform(self) -> int:
        return self._scaled(self.uniform_count)

    @property
    def cached_surface(self) -> int:
        return self._scaled(self.surface_count)

    @property
    def points_per_step(self) -> int:
        """near_per_step + uniform_per_step: the points of one sample."""
        return self.near_per_step + self.uniform_per_step

    def cache_fields(self) -> dict[str, Any]:
        """The values that determine a cache entry (per-step counts do not)."""
        return dict(
            near=self.cached_near,
            near_sigma=float(self.near_sigma),
            uniform=self.cached_uniform,
            uniform_padding=float(self.uniform_padding),
            surface=self.cached_surface,
            views=int(self.views),
            view_size=int(self.view_size),
            view_margin=float(self.view_margin),
        )


@dataclasses.dataclass(frozen=True)
class PriorSampling:
    """Where the volumetric skinning prior is sampled: offsets along the body normal (m)."""

    count: int = 20_000  # points per scan
    inside: float = 0.03  # deepest offset inside the body
    outside: float = 0.15  # farthest offset outside (loose clothes, long hair)
    jitter: float = 0.01  # isotropic Gaussian jitter
    occupancy_count: int = 20_000  # ours: naked-body occupancy samples per scan for the occupancy warm-up
    occupancy_sigma: float = 0.03  # their Gaussian offset from the body surface (m)
    # Ours: how the prior's weights spread off the body. 0 = the weights of the closest body point,
    # which tie each side of a skirt to one leg with a sharp switch between the legs. Above 0, a
    # point at distance d from the body takes the area-weighted Gaussian average of the body's
    # vertex weights with sigma = spread_min + spread * d ("diffused" skinning): the same on the
    # body, a smooth blend of both legs between them.
    spread: float = 0.0
    spread_min: float = 0.02  # sigma at the body (m): about the spacing of the vertices below
    spread_vertices: int = 3000  # body vertices drawn by area to diffuse over (of Anny's 13k: 2.5 cm apart)
    spread_neighbours: int = 128  # of those, the nearest that take part (~11 cm around; 0.9 s for 20k points)
    spread_blend: float = 0.01  # closest-point weights within this of the body, diffused beyond twice it (m)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    z_shape_dim: int = 64  # reference: 64
    z_detail_dim: int = 64  # reference: 64
    # Canonical box (m), body-centred at the rest root, Z up, -Y front: holds the legs-spread
    # canonical body of 1.5-2.0 m people with clothes and hair (ours; the reference normalises scans).
    box_min: tuple[float, float, float] = (-0.95, -0.5, -1.05)
    box_max: tuple[float, float, float] = (0.95, 0.4, 1.15)
    generator_channels: tuple[int, ...] = (256, 128, 64, 64)  # reference
    generator_base: tuple[int, int, int] = (8, 2, 8)  # (z, y, x): reference 2x8x8, thin along depth (our y)
    occupancy_width: int = 256  # reference
    occupancy_depth: int = 4  # reference
    occupancy_skip: int | None = None  # reference "skip at layer 4" of a 4-layer net: no inner skip
    occupancy_activation: Activation = "softplus"  # reference: Softplus(beta=100)
    encoding_frequencies: int = 4  # reference: 4 frequencies, 27-d
    # Ours: a learned feature grid shared by all subjects (size-neutral space), sampled next to
    # the generated volume: the fine detail every body has (faces, hands, hems) without a
    # costly finer generator level. 0 channels = the reference (none); the shape is (z, y, x).
    shared_grid_channels: int = 0
    shared_grid_shape: tuple[int, int, int] = (64, 32, 64)
    # Ours: blend the shared grid's cell corners with smoothstep weights (C1) instead of trilinear
    # ones (C0, whose kinks at the cell faces show as facets in the normals).
    shared_grid_smoothstep: bool = False
    skinning_width: int = 128  # reference
    skinning_depth: int = 4  # reference
    skinning_temperature: float = 20.0  # reference: softmax(20 * logits)
    skinning_activation: Activation = "softplus"  # reference
    skinning_encoding_frequencies: int = 0  # reference: raw xyz
    warp_width: int = 128  # reference
    warp_depth: int = 4  # reference
    warp_beta_scale: float = 0.1  # reference: conditioned on betas / 10
    softplus_beta: float = 100.0  # reference
    weight_norm: bool = True  # reference (occupancy net)
    skinning_grid: tuple[int, int, int] = (64, 16, 64)  # (z, y, x) voxels: Fast-SNARF 16x64x64, thin along depth
    init_bones: tuple[str, ...] = MAJOR_BONES
    broyden_iters: int = 10  # Fast-SNARF
    broyden_tol: float = 1e-4  # Fast-SNARF (normalised units ~ metres here)
    broyden_diverge: float = 0.5  # Fast-SNARF
    duplicate_root_tol: float = 1e-3  # ours: candidates converging within this (m) are evaluated once (max unchanged)
    invalid_logit: float = -1e3  # occupancy logit of candidates without a valid root (reference: very negative)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 16  # reference: 16 per GPU
    lr: float = 1e-3  # reference: Adam 1e-3
    lr_grid: float = 1e-2  # ours: the shared feature grid (a cell sees few points per step: feature grids take ~10x the MLP rate)
    lr_latent: float = 1e-2  # ours: auto-decoder codes (reference: lr); a code sees a gradient only when its scan is in the batch
    lr_decay_steps: int = 100_000  # ours: cosine decay to lr_min over this many steps
    lr_min_ratio: float = 0.1
    grad_clip: float = 0.1  # reference
    w_occupancy: float = 1.0  # reference
    w_bone_occupancy: float = 1.0  # reference, first epoch only
    w_joint_skinning: float = 10.0  # reference, first epoch only
    w_body_skinning: float = 10.0  # ours: the skinning prior (body weights around the body) (0 = the reference)
    body_skinning_steps: int = 1_000_000  # ours: ... for this many steps (whole run; reference auxiliaries stop after aux_steps)
    skinning_warmup_steps: int = 300  # ours: fit the skinning field to the body model's weights before step 1 (0 = the reference)
    skinning_prior: PriorSampling = dataclasses.field(default_factory=PriorSampling)  # ours: where those weights are sampled
    skinning_warmup_lr: float = 1e-2
    occupancy_warmup_steps: int = 300  # ours: fit the occupancy to the naked canonical body before step 1 (0 = the reference)
    occupancy_warmup_lr: float = 3e-3
    warmup_subjects: int = 16  # ours: scans per warm-up step, drawn at random (all when there are fewer): the warm-ups
    # cost the same for 16 scans or 256 (on 256 scans with every scan in every step, 12 minutes did not finish the first)
    w_warp: float = 10.0  # reference
    w_latent: float = 1e-3  # reference
    aux_steps: int = 300  # reference: the auxiliary losses run in the first epoch (~300 steps of 16 on ~500 scans x 10 passes)
    bone_samples_per_bone: int = 10  # points per bone for the bone-occupancy loss (ours)
    warp_vertices: int = 2000  # body-model vertices per scan for the warp loss (ours)
    max_steps: int = 300_000  # reference: ~300 epochs of 10 passes over ~500 scans
    checkpoint_seconds: float = 180.0  # the issue: "every few minutes"
    log_every: int = 10
    seed: int = 0
    workers: int = 0  # DataLoader workers
    bf16_autocast: bool = False  # ours: generator and occupancy net under bfloat16 autocast (benchmarks/train_step.py)
    # Ours (issue 17, experimental): the per-step skinning grid's field evaluated only at voxels within this many
    # m of each scan's canonical body, the others taking their nearest such voxel's weights (0: every voxel).
    # 20 cm: a quarter of the voxels, the grid build 0.32 -> 0.10 s for 8 subjects (docs/runs/grid-band-2026-12-18).
    skinning_grid_band: float = 0.0
    eval_points: int = 20_000  # held-out posed query points per scan for posed IoU
    # Ours: the model file and metrics come from an exponential moving average of the weights
    # with this decay per step (0 = the raw weights of the last step, as the reference).
    weight_average_decay: float = 0.0


@dataclasses.dataclass(frozen=True)
class DetailConfig:
    """Stage two (the detail stage): the normal network, the implicit renderer, the discriminator, losses, optimisers.

    Defaults are the reference's fine stage (../shared/design/reference.md, "Fine stage in numbers");
    ``cpu-small`` narrows the networks and halves the resolution.
    """

    # -- the normal network: MLP on [encoded canonical point, occupancy feature f, z_detail] -> canonical normal
    normal_width: int = 256  # reference
    normal_depth: int = 8  # reference
    normal_skip: int | None = 4  # reference: the input is re-injected at layer 4
    normal_encoding_frequencies: int = 4  # reference: 4 frequencies (27 dims)
    normal_activation: Activation = "softplus"  # reference: Softplus(beta=100), as the occupancy net
    normal_weight_norm: bool = True  # reference
    # Ours: "residual" predicts an offset to the coarse normal (the occupancy gradient), the last layer
    # starting at zero, so that the untrained network gives the coarse normals; "direct" is the reference.
    normal_mode: Literal["direct", "residual"] = "direct"
    # -- the implicit surface renderer (predicted normal maps) and the correspondence cache
    resolution: int = 256  # reference: 256 x 256 normal maps (the issue: 128 in cpu-small)
    march_steps: int = 128  # reference: 128 uniform steps over the depth range
    secant_steps: int = 8  # reference: 8 secant steps at occupancy 0.5
    # Reference: only points within 0.1 (its normalised units, about metres here) of the posed body are
    # queried. Ours: within near_margin of the scan's and the posed body's vertices, marked on a grid of
    # near_cell (m); a ray whose first queried sample is inside has no hit.
    near_margin: float = 0.1
    near_cell: float = 0.02
    # Ours: scan surface points per scan whose canonical correspondences are cached for the cosine loss
    # (the reference solves 2000 of its 100k for every step; frozen coarse networks make them cacheable).
    surface_points: int = 20_000
    surface_per_step: int = 2000  # reference: the cosine normal loss on 2000 surface points per scan
    # Ours: train on at most this many of the training scans, a fixed draw (0: all). Each scan's correspondence cache
    # costs ~45 s on 2 cores and, with cache_features, ~36 MB of memory at 128^2: a stage-one set of 256 scans would
    # need 3 hours and 9 GB before the first step.
    max_scans: int = 0
    # Ours: keep the frozen occupancy features f at every cached point in memory (half precision, ~36 MB per
    # scan at 128^2) instead of recomputing them every step (a fifth of a cpu-small step).
    cache_features: bool = False
    # -- the discriminator (StyleGAN2-like residual, from GSN): channels from the input block to the 4x4 head
    disc_channels: tuple[int, ...] = (64, 128, 256, 512, 512, 512, 512)  # reference: 6 down blocks 256 -> 4
    mbstd_group: int = 4  # reference: minibatch standard deviation over groups of 4
    mbstd_channels: int = 1  # reference (StyleGAN2)
    # Ours: the real and the predicted map of a pixel are both masked by the two silhouettes' intersection, so
    # that the discriminator judges normals, not the frozen coarse silhouette (reference: each its own mask).
    shared_mask: bool = True
    # How the real maps sample the scans' cached maps (view_size px, twice the cpu-small resolution): "point", one
    # cached pixel under each ray, as the predicted maps cast one ray per pixel (reference: its scans are rasterised
    # at the map resolution, one sample per pixel), covered when no background pixel touches it; "box", the mean of
    # each pixel's block with the length test of coverage (ours before 2026-12-25: smoother than any raycast map, so
    # the GAN term could learn to blur; docs/detail.md). Files and checkpoints without the field were trained "box".
    real_maps: Literal["point", "box"] = "point"
    # -- losses
    adversarial: bool = True  # False: the ablation without the GAN term (``--no-adversarial``)
    w_gan: float = 1.0  # reference
    w_normal: float = 1.0  # reference: (1 - cos) normal loss
    w_latent: float = 1e-3  # reference: z_detail L2
    r1_gamma: float = 10.0  # reference: R1 on real maps, gamma 10 ...
    r1_interval: int = 16  # ... every 16 steps (lazy, weighted gamma / 2 x 16)
    # -- optimisers
    batch_size: int = 8  # reference
    lr: float = 2e-3  # reference: detail codes and normal MLP, Adam (0.9, 0.999)
    betas: tuple[float, float] = (0.9, 0.999)  # reference
    disc_lr: float = 2e-3  # reference
    disc_betas: tuple[float, float] = (0.0, 0.99)  # reference
    grad_clip: float = 0.1  # reference (normal MLP and codes; the discriminator is not clipped)
    # Ours: the reference's fine-stage length is not in its configs; stage one's step count.
    max_steps: int = 300_000

    def __post_init__(self) -> None:
        for name in ("normal_width", "normal_depth", "resolution", "march_steps", "surface_points",
                     "surface_per_step", "mbstd_group", "r1_interval", "batch_size", "max_steps"):
            if int(getattr(self, name)) < 1:
                raise GdnaError(f"detail config: {name} must be >= 1, got {getattr(self, name)}")
        if int(self.max_scans) < 0:
            raise GdnaError(f"detail config: max_scans must be >= 0 (0: every training scan), got {self.max_scans}")
        for name in ("near_margin", "near_cell", "lr", "disc_lr", "grad_clip"):
            if not float(getattr(self, name)) > 0:
                raise GdnaError(f"detail config: {name} must be > 0, got {getattr(self, name)}")
        if len(self.disc_channels) < 2 or self.resolution != DISC_HEAD_SIZE * 2 ** (len(self.disc_channels) - 1):
            raise GdnaError(f"detail config: {len(self.disc_channels) - 1} discriminator blocks halve resolution "
                            f"{self.resolution} to {self.resolution / 2 ** max(len(self.disc_channels) - 1, 0):g}, "
                            f"not the {DISC_HEAD_SIZE} x {DISC_HEAD_SIZE} head (give resolution / 4 = 2^blocks)")


# The discriminator's head works on 4 x 4 maps (StyleGAN2).
DISC_HEAD_SIZE = 4


@dataclasses.dataclass(frozen=True)
class Config:
    name: str = "paper"
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)  # per-scan caches and per-step points
    detail: DetailConfig = dataclasses.field(default_factory=DetailConfig)  # stage two (absent in older files: defaults)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(data: dict) -> Config:
        if isinstance(data.get("detail"), dict):
            data = {**data, "detail": {**DETAIL_LEGACY, **data["detail"]}}
        return _build(Config, data, "config")


# [detail] fields added after detail runs were written, with the value those runs used: a saved config without
# the field was trained so (a config built from a preset or TOML gets the field's default).
DETAIL_LEGACY = {"real_maps": "box"}


PAPER = Config(train=dataclasses.replace(TrainConfig(), w_body_skinning=0.0, skinning_warmup_steps=0,
                                         occupancy_warmup_steps=0,
                                         skinning_prior=PriorSampling(count=0, occupancy_count=0)))
CPU_SMALL = Config(
    name="cpu-small",
    model=dataclasses.replace(
        ModelConfig(),
        generator_channels=(64, 32, 16),  # two upsamplings; the third cost 3/4 of a CPU step
        generator_base=(8, 4, 8),  # a (32, 16, 32) volume: 5.6 cm along depth instead of 11 cm
        encoding_frequencies=6,  # finest period 6 cm instead of 25 cm: the coarse volume alone is too smooth
        # occupancy_width: the reference's 256. Fitting one scan's canonical occupancy for 500 steps
        # from scratch reached IoU 0.82 at 256 against 0.78 at 128 (lr 3e-3, 8 encoding frequencies
        # and no weight norm did not help); the step costs little more, the root search dominates.
        # A shared 64x32x64 grid of 8 features (3 cm cells): fitting 8 scans' canonical occupancy
        # from scratch for 500 steps reached IoU 0.76 against 0.67 without it; a 128x64x128 grid
        # fitted the training points better (BCE 0.17 against 0.30 at step 400) but not fresh ones.
        shared_grid_channels=8,
        shared_grid_shape=(64, 32, 64),
        occupancy_activation="relu",  # Softplus(100) costs ~3x ReLU on this CPU (reference.md)
        skinning_width=64,
        skinning_depth=3,
        skinning_encoding_frequencies=3,  # ours: a 64x3 net on raw xyz is too smooth (warmed-up skinning L1 vs GT 0.46 -> 0.17)
        warp_width=64,
        warp_depth=3,
        skinning_grid=(48, 12, 48),
    ),
    # lr, lr_grid, weight_average_decay and twice the cached points: on 16 scans (8 subjects x 2
    # poses), 1500 steps reached posed IoU 0.914 against 0.896 at (1e-3, 1e-2, no average, 1x cache);
    # the average with twice the cache alone gave 0.898 (docs/training.md, run E).
    train=dataclasses.replace(TrainConfig(), batch_size=8, max_steps=1500, lr_decay_steps=1500, grad_clip=1.0,
                              lr=2e-3, lr_grid=2e-2, weight_average_decay=0.99),
    sampling=dataclasses.replace(SamplingConfig(), scale=2.0),
    # The issue: 128 x 128 maps; the networks narrowed for the CPU (a 6-layer 128-wide ReLU normal net has
    # 1/3.6 of the multiply-adds per point of the reference's 8 x 256 one, and ReLU costs ~1/3 of Softplus(100)
    # here), 6 encoding frequencies as the occupancy net's, a discriminator of 5 blocks (128 to 4) from 8
    # channels (at 16 its convolutions were a third of a step). The normal net predicts a residual on the
    # coarse normal: started from scratch ("direct"), 20 steps left the training maps at 60 degrees from the
    # scans' against the coarse normals' 13; the cached features save recomputing f every step.
    # The correspondence cache queries only within 4 cm of the scan (1 cm cells), with 64 march and 6 secant
    # steps: on a side view of a default-model training scan, 0.38 of the posed queries of 0.1 / 128 / 8, and
    # 99.7 % of the same hits at the same points (0.3 % fewer; the coarse surface of a training scan lies that
    # close to the scan: silhouette IoU ~0.96).
    # R1 gamma 0.4: StyleGAN2-ADA's heuristic gamma = 0.0002 R^2 / batch for R = 128, batch 8 (the reference's 10
    # is for its 256^2 maps and wide discriminator). With 10, a discriminator trained alone on real against
    # coarse maps of the default model's scans kept its logit gap at 0.05 after 200 steps (0.45 with 0.4), and
    # in 600 steps of the detail stage its loss stayed at 1.36 (2 ln 2 = 1.39): the GAN term carried no signal.
    detail=dataclasses.replace(DetailConfig(), resolution=128, normal_width=128, normal_depth=6, normal_skip=3,
                               normal_encoding_frequencies=6, normal_activation="relu",
                               disc_channels=(8, 16, 32, 64, 128, 128), max_steps=1500, near_margin=0.04,
                               near_cell=0.01, march_steps=64, secant_steps=6, cache_features=True,
                               normal_mode="residual", r1_gamma=0.4),
)
PRESETS = {"paper": PAPER, "cpu-small": CPU_SMALL}
DEFAULT_PRESET = "cpu-small"


def load_config(spec: str | Path | None) -> Config:
    """A preset name or a TOML file (tables ``[model]``/``[train]`` override the preset named by ``preset``)."""
    if spec is None:
        return _checked(PRESETS[DEFAULT_PRESET], f"preset {DEFAULT_PRESET}")
    if str(spec) in PRESETS:
        return _checked(PRESETS[str(spec)], f"preset {spec}")
    path = Path(spec)
    if not path.exists():
        raise ConfigError(f"{spec}: not a preset ({', '.join(PRESETS)}) and no such file")
    if path.is_dir():
        raise ConfigError(f"{spec}: is a folder, expected a preset ({', '.join(PRESETS)}) or a TOML file")
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: not a readable TOML file ({str(exc).splitlines()[0]})") from None
    base_name = data.pop("preset", DEFAULT_PRESET)
    if base_name not in PRESETS:
        raise ConfigError(f"{path}: unknown preset {base_name!r} (choose {', '.join(PRESETS)})")
    merged = PRESETS[base_name].to_dict()
    for section, values in data.items():
        if section not in ("model", "train", "sampling", "detail") or not isinstance(values, dict):
            raise ConfigError(f"{path}: unknown section {section!r} (use [model], [train], [sampling] and [detail])")
        merged[section].update(values)
    merged["name"] = f"{base_name}+{path.name}"
    return _checked(_build(Config, merged, str(path)), str(path))


def _checked(config, where: str):
    """``config`` after checking every ``Literal``-typed field in it and in its nested dataclasses."""
    hints = typing.get_type_hints(type(config))
    for field in dataclasses.fields(config):
        value, hint = getattr(config, field.name), hints[field.name]
        if dataclasses.is_dataclass(value):
            _checked(value, where)
        elif isinstance(value, tuple) and value and all(dataclasses.is_dataclass(v) for v in value):
            for item in value:
                _checked(item, where)
        elif _has_literal(hint):
            _coerce(value, hint, f"{where}: {type(config).__name__}.{field.name}")
    return config


def _has_literal(hint) -> bool:
    return typing.get_origin(hint) is Literal or any(_has_literal(a) for a in typing.get_args(hint))


def _build(cls, data: dict, where: str):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(f"{where}: unknown key {sorted(unknown)[0]!r} in {cls.__name__}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: {name} must be a table")
            kwargs[name] = _build(hint, value, where)
        else:
            kwargs[name] = _coerce(value, hint, f"{where}: {cls.__name__}.{name}")
    return cls(**kwargs)


def _coerce(value, hint, where: str):
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list")
        inner = args[0]
        if len(args) != 2 or args[1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where} must have {len(args)} values")
            return tuple(_coerce(v, a, where) for v, a in zip(value, args))
        return tuple(_coerce(v, inner, where) for v in value)
    if origin is Literal:
        if any(type(value) is type(a) and value == a for a in args):
            return value
        raise ConfigError(f"{where} must be one of {', '.join(map(repr, args))}, got {value!r}")
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        return _coerce(value, next(a for a in args if a is not type(None)), where)
    if hint is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if hint in (int, str, bool) and type(value) is hint:
        return value
    raise ConfigError(f"{where} must be {getattr(hint, '__name__', hint)}, got {type(value).__name__}")
