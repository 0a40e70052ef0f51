"""The Python API: what ``gdna sample``, ``gdna repose``, ``gdna render`` and ``gdna fit --body-only`` do,
as functions that return arrays and dataclasses instead of writing files.

Example::

    from gdna_cli import api

    model = api.load_model()                                   # the shipped default model
    avatars = api.sample(model, count=2, seed=0, resolution=128)
    posed = api.repose(avatars[0], "walk")                     # (T, V, 3) vertices and normals
    front, back = api.render(avatars[0], views=2, size=256)    # (256, 256, 3) uint8 each

The objects are the ones the CLI writes: an :class:`~gdna_cli.formats.avatar.Avatar` is what an
avatar file holds (``write_avatar(path, avatar)`` / ``read_avatar(path)`` in
:mod:`gdna_cli.formats.avatar`), and ``api.sample(model, count=n, seed=s)`` gives exactly the avatars
``gdna sample --count n --seed s`` writes at the same resolution and bf16 setting. The commands
(:mod:`gdna_cli.commands`) call the functions here and add the file output and progress bars.

Importing this module is light (numpy only); torch and the body model load on first use. Errors in
the input raise :class:`~gdna_cli.errors.GdnaError` with a one-line message.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from gdna_cli.errors import GdnaError

if TYPE_CHECKING:  # heavy modules: imported inside the functions
    import torch

    from gdna_cli.body import BodyModel
    from gdna_cli.fit.command import Registration
    from gdna_cli.fit.full import FittedScan
    from gdna_cli.formats.avatar import Avatar
    from gdna_cli.formats.modelfile import ModelFile
    from gdna_cli.formats.sequence import PoseSequence
    from gdna_cli.inference import InferenceConfig

__all__ = ["Model", "PosedMeshes", "load_model", "sample", "iter_samples", "repose", "render", "fit"]

# Frame margin of renders (fraction of the half extent), as render.fit_frame's default.
RENDER_MARGIN = 0.05


# --------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class Model:
    """A model file loaded for sampling: the network and its metadata (``modelfile``), the body model
    it was trained on (``body``), and ``model_id`` ('<file name> sha256:<16 hex>'), which every avatar
    sampled from it records."""

    modelfile: ModelFile
    body: BodyModel
    model_id: str

    @property
    def path(self) -> Path:
        return self.modelfile.path

    @property
    def device(self) -> torch.device:
        return self.modelfile.model.box_min.device

    @property
    def rig(self) -> str:
        return self.modelfile.rig

    @property
    def bone_names(self) -> tuple[str, ...]:
        return tuple(self.modelfile.bone_names)


def load_model(path: str | Path | None = None, device: str | torch.device | None = None) -> Model:
    """Load a model file written by ``gdna train`` (``RUN/model.pt``), or the shipped default model.

    Args:
        path: the model file; None: the model shipped with gdna-cli.
        device: "cpu", "cuda", a torch.device; None: CUDA when present, else the CPU.

    Returns:
        a :class:`Model` for :func:`sample`.

    Example::

        model = gdna_cli.load_model()                      # the default model
        mine = gdna_cli.load_model("runs/first/model.pt", device="cpu")
    """

    from gdna_cli.body import load_body_model
    from gdna_cli.formats.modelfile import default_model_path, load_model_file
    from gdna_cli.inference import check_model_rig, model_id

    if path is None:
        path = default_model_path()
        if path is None:
            raise GdnaError("give a model file: this install ships no default model (train one with gdna train)")
    from gdna_cli.devices import choose_device

    dev = choose_device(None if device is None else str(device))
    modelfile = load_model_file(path, dev)
    body = load_body_model()
    check_model_rig(modelfile, body)
    return Model(modelfile, body, model_id(modelfile.path))


def _as_model(model: Model | str | Path | None) -> Model:
    return model if isinstance(model, Model) else load_model(model)


# --------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------


def inference_config(resolution: int, bf16: bool | None, device: torch.device, normals: str = "grid") -> InferenceConfig:
    """The meshing settings of a sample run; bf16 None: where the device has native bf16. Checks the resolution
    and the normals' source (InferenceConfig.normals)."""
    from gdna_cli.inference import NORMAL_SOURCES, InferenceConfig, mise_steps, native_bf16

    if normals not in NORMAL_SOURCES:
        raise GdnaError(f"--normals {normals!r}: choose {' or '.join(NORMAL_SOURCES)}")
    config = InferenceConfig(resolution=resolution, bf16=native_bf16(device) if bf16 is None else bool(bf16),
                             normals=normals)
    mise_steps(config)
    return config


def iter_samples(model: Model, indices: Iterable[int], seed: int, *, config: InferenceConfig,
                 truncation: float | None = None, betas: np.ndarray | None = None, same: str | None = None,
                 detail: bool = True, prior: str = "pca") -> Iterator[tuple[int, Avatar]]:
    """(k, avatar) for each sample index k of the run with ``seed``, one at a time (as ``gdna sample`` writes them).

    Sample k draws from its own random stream, so it does not depend on which other indices are drawn.
    betas: (6,) float32 already checked, or None (drawn from the training subjects' distribution).
    same: "shape" (sample 0's shape, sample k's detail code), "detail" (the reverse) or None; detail: False gives
    a model with a detail network its coarse normals (both need a detail network: inference.check_detail_options).
    prior: the latent prior the codes are drawn from (formats.modelfile.LATENT_PRIORS; ``gdna sample --prior``).
    """
    from gdna_cli.inference import check_detail_options, pair_indices, sample_avatar

    check_detail_options(model.modelfile, same, detail)
    for k in indices:
        shape_index, detail_index = pair_indices(k, same)
        yield k, sample_avatar(model.modelfile, model.body, k, seed, truncation=truncation, betas=betas,
                               config=config, model_identity=model.model_id, shape_index=shape_index,
                               detail_index=detail_index, detail=detail, prior=prior)


def sample(model: Model | str | Path | None = None, count: int = 1, seed: int = 0, truncation: float | None = None,
           betas=None, resolution: int = 256, bf16: bool | None = False, same: str | None = None,
           detail: bool = True, normals: str = "grid", prior: str = "pca") -> list[Avatar]:
    """Sample new avatars: rigged canonical meshes with skinning weights (the avatar files of ``gdna sample``).

    Args:
        model: a :class:`Model` from :func:`load_model`, a model file path, or None (the default model).
        count: number of avatars; they are samples 0 .. count-1 of the run with ``seed``.
        seed: random seed; the same seed gives the same avatars as ``gdna sample --seed``.
        truncation: draw the latents with |eps| <= truncation standard deviations (None: no bound).
        betas: body shape of every avatar, (6,) in [0, 1] (gender, age, muscle, weight, height,
            proportions); None: drawn from the training subjects' distribution.
        resolution: mesh resolution along the canonical box's longest side, 8 x a power of two
            (256, the CLI's default, takes about a minute per avatar on a laptop CPU; 64 or 128 for a quick look).
        bf16: bf16 autocast for the occupancy queries; None: where the hardware has native bf16
            (the CLI's default). False gives the CLI's output with ``--no-bf16``.
        same: "shape": every avatar has sample 0's shape (z_shape and betas) with its own detail code
            (``gdna sample --same-shape``); "detail": sample 0's detail code with its own shape; None: neither.
            Needs a model with a detail network.
        detail: False: a model with a detail network gives its coarse normals (``--no-detail``); same geometry.
        normals: where the coarse vertex normals come from (``--normals``): "grid", central differences of the
            meshing grid (no extra queries), or "field", the occupancy network's gradient by autograd.
        prior: the latent prior (``--prior``): "pca", the Gaussian in the span of the training codes; "mixture",
            Gaussian kernels around the training codes in that span; "diagonal", the per-dimension Gaussian.

    Returns:
        ``count`` :class:`~gdna_cli.formats.avatar.Avatar` objects, each with vertices (V, 3) float32,
        faces (F, 3) int64, normals (V, 3), weights (V, J) (J = 31 bones), betas (6,), z_shape and z_detail.

    Example::

        avatars = gdna_cli.sample(model, count=4, seed=1, resolution=128)
        write_avatar("a.ply", avatars[0])   # from gdna_cli.formats.avatar
    """
    from gdna_cli.body import check_betas

    if count < 1:
        raise GdnaError(f"count {count}: must be at least 1")
    from gdna_cli.inference import check_truncation

    check_truncation(truncation, "truncation")
    from gdna_cli.formats.modelfile import check_prior

    check_prior(prior)
    checked = check_betas(betas, name="betas")[0].numpy() if betas is not None else None
    model = _as_model(model)
    config = inference_config(resolution, bf16, model.device, normals)
    return [avatar for _, avatar in iter_samples(model, range(count), seed, config=config, truncation=truncation,
                                                 betas=checked, same=same, detail=detail, prior=prior)]


# --------------------------------------------------------------------------------------
# Reposing
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class PosedMeshes:
    """An avatar in every frame of a pose: vertices (T, V, 3) and unit normals (T, V, 3) float32, the
    avatar's faces (F, 3), the frame rate and the pose sequence used. ``posed[t]`` is (vertices, normals)
    of frame t; ``posed.mesh(t)`` is (vertices, faces, normals), which :func:`render` takes."""

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    fps: float
    pose: PoseSequence

    @property
    def num_frames(self) -> int:
        return int(self.vertices.shape[0])

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices[t], self.normals[t]

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        return zip(self.vertices, self.normals)

    def mesh(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.vertices[t], self.faces, self.normals[t]


def _as_avatar(avatar: Avatar | str | Path) -> Avatar:
    from gdna_cli.formats.avatar import Avatar, read_avatar

    return avatar if isinstance(avatar, Avatar) else read_avatar(avatar)


def resolve_pose(avatar: Avatar, pose: PoseSequence | str | Path, frames: str | None = None, *,
                 avatar_name: str = "avatar") -> PoseSequence:
    """A pose (a PoseSequence, a pose file, a BVH file or a library name) checked against the avatar's rig
    and bones, sliced by ``frames`` ('a:b:step', None: all). An avatar of another rig is named (avatar_name)."""
    from gdna_cli.formats.avatar import check_avatar_rig, check_pose_for
    from gdna_cli.formats.poses import load_pose
    from gdna_cli.formats.sequence import PoseSequence

    check_avatar_rig(avatar, avatar_name)
    if isinstance(pose, PoseSequence):
        name = pose.source or "pose"
    else:
        name = str(pose)
        pose = load_pose(pose, rig=avatar.rig, bone_names=avatar.bone_names)
    seq = pose.frames(frames)
    check_pose_for(avatar, seq, name)
    return seq


def repose(avatar: Avatar | str | Path, pose: PoseSequence | str | Path, frames: str | None = None) -> PosedMeshes:
    """Pose an avatar by linear blend skinning (no network): the meshes ``gdna repose`` writes, in memory.

    Args:
        avatar: an :class:`~gdna_cli.formats.avatar.Avatar` or an avatar file path.
        pose: a :class:`~gdna_cli.formats.sequence.PoseSequence`, a pose file (.npz), a CMU BVH file, or a
            library name ("walk", "run", "t-pose", ...; ``gdna poses`` lists them).
        frames: the frames to use, 'a:b:step' as in Python slices (None: all).

    Returns:
        :class:`PosedMeshes` with vertices and normals (T, V, 3) float32 and the avatar's faces (F, 3).

    Example::

        posed = gdna_cli.repose(avatar, "walk")
        verts0, normals0 = posed[0]          # frame 0: (V, 3) each
    """
    from gdna_cli.formats.avatar import repose as repose_frames

    avatar = _as_avatar(avatar)
    seq = resolve_pose(avatar, pose, frames)
    verts, normals = repose_frames(avatar, seq.rotvec, seq.transl)
    return PosedMeshes(verts, normals, avatar.faces, float(seq.fps), seq)


# --------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------


def render_strip(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None, yaws: Sequence[float], size: int
                 ) -> np.ndarray:
    """Normal maps from several yaws, all framed alike -> (len(yaws), size, size, 3) uint8."""
    from gdna_cli.geometry import vertex_normals
    from gdna_cli.render import render_normal_maps

    n = vertex_normals(vertices, faces) if normals is None else normals
    maps, _, _ = render_normal_maps(np.asarray(vertices, np.float64), faces, np.asarray(n, np.float64), list(yaws), size,
                                    RENDER_MARGIN)
    return maps


def _mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """vertices (V, 3), faces (F, 3), normals (V, 3) or None from what :func:`render` takes."""
    from gdna_cli.formats.meshes import read_mesh

    if isinstance(mesh, (str, Path)):
        return read_mesh(mesh)
    if isinstance(mesh, PosedMeshes):
        raise GdnaError("render one frame of posed meshes: render(posed.mesh(t))")
    if isinstance(mesh, (tuple, list)) and len(mesh) in (2, 3):
        v, f, n = (*mesh, None) if len(mesh) == 2 else mesh
    elif hasattr(mesh, "vertices") and hasattr(mesh, "faces"):  # an Avatar, a trimesh.Trimesh, ...
        v, f, n = mesh.vertices, mesh.faces, getattr(mesh, "normals", None)
    else:
        raise GdnaError(f"render: expected an avatar, a mesh file, (vertices, faces[, normals]) or a mesh object, "
                        f"got {type(mesh).__name__}")
    v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise GdnaError(f"render: vertices must be (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise GdnaError("render: face indices out of range")
    if n is not None and np.shape(n) != v.shape:
        raise GdnaError(f"render: normals must be {v.shape}, got {np.shape(n)}")
    return v, f, None if n is None else np.asarray(n, np.float64)


def render(mesh, views: int | Sequence[float] = 2, size: int = 512) -> list[np.ndarray]:
    """Camera-space normal maps of a mesh (orthographic, framed on the body; gDNA's colours), as ``gdna render``.

    Args:
        mesh: an :class:`~gdna_cli.formats.avatar.Avatar` (its stored normals), a mesh file path, a
            (vertices (V, 3), faces (F, 3)[, normals (V, 3)]) tuple such as ``PosedMeshes.mesh(t)``, or an
            object with ``vertices`` and ``faces`` (a trimesh.Trimesh). Metres, Z up, facing -Y.
        views: N evenly spaced views turning from the front (2: front and back), or a list of yaws in degrees.
        size: image side in pixels (at least 16).

    Returns:
        one (size, size, 3) uint8 image per view, all framed alike.

    Example::

        front, back = gdna_cli.api.render(avatar, views=2, size=256)
        PIL.Image.fromarray(front).save("front.png")
    """
    from gdna_cli.render import select_platform, view_yaws

    if isinstance(views, (int, np.integer)):
        if views < 1:
            raise GdnaError(f"views {views}: must be at least 1")
        yaws = view_yaws(int(views))
    else:
        yaws = [float(y) for y in views]
        if not yaws:
            raise GdnaError("views: give at least one yaw")
    if size < 16:
        raise GdnaError(f"size {size}: must be at least 16 pixels")
    v, f, n = _mesh_arrays(mesh)
    select_platform()  # fail early, with the package names, when no offscreen OpenGL works
    return list(render_strip(v, f, n, yaws, size))


# --------------------------------------------------------------------------------------
# Fitting
# --------------------------------------------------------------------------------------


def _as_scan(scan, config):
    """A RawScan from what :func:`fit` takes (a file, an (N, 3) cloud, (vertices, faces), a mesh object)."""
    from gdna_cli.fit.scan import load_scan, scan_from_arrays

    if isinstance(scan, (str, Path)):
        return load_scan(scan, config)
    if isinstance(scan, (tuple, list)) and len(scan) == 2:
        return scan_from_arrays(scan[0], scan[1], config)
    if hasattr(scan, "vertices"):
        return scan_from_arrays(scan.vertices, getattr(scan, "faces", None), config)
    return scan_from_arrays(scan, None, config)


def fit(scan, body_only: bool = True, *, model: Model | str | Path | None = None, units: str = "auto",
        up: str = "auto", front: str = "auto", config=None, latent_config=None, verbose: bool = True
        ) -> Registration | FittedScan:
    """Fit a raw scan: the body registration (``gdna fit --body-only``), or with ``body_only=False`` the
    model's shape code, betas and pose on top of it (``gdna fit``).

    Args:
        scan: a scan file (ply, obj, glb, off, stl, xyz), a point cloud (N, 3), a (vertices (V, 3), faces (F, 3))
            tuple, or an object with ``vertices`` (and ``faces``), such as a trimesh.Trimesh. Any units,
            up axis and facing.
        body_only: True: the registration alone; False: the full fit.
        model: for the full fit, a :class:`Model`, a model file, or None (the shipped model).
        units: auto|m|cm|mm|in|free (auto: from the extent; free: a fitted scale).
        up, front: auto|x|y|z|-x|-y|-z: the scan's up axis and the axis the person faces.
        config: a :class:`gdna_cli.fit.config.RegistrationConfig` (None: the defaults the CLI uses).
        latent_config: a :class:`gdna_cli.fit.latent.LatentFitConfig` for the full fit (None: the defaults).
        verbose: print the guesses (units, axes, notices, a poor fit) on stderr as the CLI does.

    Returns:
        body_only: a :class:`gdna_cli.fit.command.Registration`: body_scan (V, 3) the fitted body in the scan's
        frame and units, body_norm (V, 3) in the normalised frame, faces (F, 3), betas (6,), rotvec (J, 3),
        transl (3,), scan_to_normalised (4, 4) and metrics (what metrics.json holds); ``write_registration(reg,
        out)`` (same module) writes the CLI's files.
        Otherwise a :class:`gdna_cli.fit.full.FittedScan`: registration (as above), avatar (the canonical rigged
        :class:`~gdna_cli.formats.avatar.Avatar`), fitted_scan (V, 3) the posed fitted surface in the scan's frame
        and units, faces, latent (code, betas, pose), metrics (distances, F-score, seconds, ``poor_fit``);
        ``write_fit(result, out)`` (same module) writes the CLI's files.

    Example::

        reg = gdna_cli.api.fit("scan.obj", units="cm")
        print(reg.metrics["scan_to_body_mean_m"], reg.betas)
        full = gdna_cli.api.fit("scan.obj", body_only=False)
        print(full.metrics["fit"]["scan_to_fit_mean_m"], full.poor)
    """
    import time

    from gdna_cli.fit.command import check_choices, register_loaded
    from gdna_cli.fit.config import RegistrationConfig
    from gdna_cli.fit.scan import notice

    config = RegistrationConfig() if config is None else config
    check_choices(units, up, front)
    start = time.perf_counter()
    raw = _as_scan(scan, config)
    log = notice if verbose else (lambda message: None)
    if body_only:
        return register_loaded(raw, units=units, up=up, front=front, config=config, log=log, start=start)
    from gdna_cli.fit.full import fit_loaded
    from gdna_cli.fit.latent import LatentFitConfig

    loaded = _as_model(model)
    return fit_loaded(raw, loaded.modelfile, loaded.model_id, units=units, up=up, front=front,
                      registration_config=config, config=LatentFitConfig() if latent_config is None else latent_config,
                      log=log, start=start)
