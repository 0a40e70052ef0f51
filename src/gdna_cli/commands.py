"""The work behind ``gdna sample``, ``gdna repose`` and ``gdna render``: output naming, progress bars, renders.

The computation is the Python API's (:mod:`gdna_cli.api`); this module adds the files and progress bars.
Each ``run_*`` function validates everything it can before any expensive work or any write,
writes its files as one output set (:class:`gdna_cli.fileio.output_set`: locked, staged, moved into place
whole, with a manifest), and returns the list of paths it wrote.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gdna_cli.errors import GdnaError
from gdna_cli.progress import advance as _advance
from gdna_cli.progress import progress_bar

FORMATS = ("ply", "obj", "glb")
# Yaws of the per-avatar render: front and back (render.py's convention).
FRONT_BACK = (0.0, 180.0)
# Views of a turntable when --views is not given.
TURNTABLE_VIEWS = 36
# Seconds per turntable frame.
TURNTABLE_FRAME_S = 0.08
# Render image sides: below 16 px nothing is recognisable; 4096 px is a 48 MB float image per view.
MIN_RENDER_SIZE = 16
MAX_RENDER_SIZE = 4096
# Views per mesh: one a degree is more than any turntable needs.
MAX_VIEWS = 360


def check_format(fmt: str) -> str:
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise GdnaError(f"--format {fmt!r}: choose {', '.join(FORMATS)}")
    return fmt


# --------------------------------------------------------------------------------------
# Posed outputs shared by sample and repose
# --------------------------------------------------------------------------------------


def write_posed_frames(avatar, seq, folder: Path, fmt: str, *, show_progress: bool = True, label: str = "repose") -> list[Path]:
    """One posed mesh per frame (frame_0000.<fmt> ...) in folder. seq: a validated PoseSequence."""
    from gdna_cli.formats.avatar import iter_reposed
    from gdna_cli.formats.meshes import write_mesh

    written = []
    with progress_bar(show_progress) as bar:
        task = bar.add_task(label, total=seq.num_frames) if bar is not None else None
        for t, (v, n) in enumerate(iter_reposed(avatar, seq.rotvec, seq.transl, reuse=True)):
            written.append(write_mesh(folder / f"frame_{t:04d}.{fmt}", v, avatar.faces, n))
            _advance(bar, task)
    return written


def pose_label(pose: str) -> str:
    return Path(pose).stem or "pose"


# --------------------------------------------------------------------------------------
# gdna repose
# --------------------------------------------------------------------------------------


def run_repose(avatar_path: Path, pose: str, out: Path, *, frames: str | None = None, fmt: str = "ply",
               show_progress: bool = True, overwrite: bool = False) -> tuple[list[Path], object]:
    """Repose an avatar file; returns (written paths, the pose sequence used)."""
    from gdna_cli.api import resolve_pose
    from gdna_cli.fileio import file_sha256, output_set
    from gdna_cli.formats.avatar import read_avatar
    from gdna_cli.formats.gltf import write_glb

    fmt = check_format(fmt)
    avatar = read_avatar(avatar_path)
    seq = resolve_pose(avatar, pose, frames, avatar_name=str(avatar_path))
    glb_name = f"{Path(avatar_path).stem}_{pose_label(pose)}.glb"
    planned = [glb_name] if fmt == "glb" else [f"frame_{t:04d}.{fmt}" for t in range(seq.num_frames)]
    settings = {"avatar": Path(avatar_path).name, "avatar_sha256": file_sha256(avatar_path), "pose": pose,
                "frames": frames, "format": fmt}
    with output_set(out, "repose", settings, overwrite=overwrite, planned=planned) as outs:
        if fmt == "glb":
            written = [write_glb(outs.dir / glb_name, avatar, seq.rotvec, seq.transl, seq.fps)]
        else:
            written = write_posed_frames(avatar, seq, outs.dir, fmt, show_progress=show_progress)
    return outs.final(written), seq


# --------------------------------------------------------------------------------------
# gdna render
# --------------------------------------------------------------------------------------


def side_by_side(images: Sequence[np.ndarray], labels: Sequence[str] | None = None) -> np.ndarray:
    from gdna_cli.render import contact_sheet

    return contact_sheet(list(images), labels=list(labels) if labels else None, columns=len(images))


def write_gif(path: Path, frames: np.ndarray, seconds_per_frame: float) -> Path:
    """An endlessly looping animated GIF of frames (N, H, W, 3) uint8, atomically."""
    from PIL import Image

    from gdna_cli.fileio import atomic_output

    images = [Image.fromarray(f) for f in frames]
    with atomic_output(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], loop=0,
                       duration=int(round(seconds_per_frame * 1000)))
    return path


def run_render(meshes: Sequence[Path], out: Path, *, views: int | None = None, size: int = 512, turntable: bool = False,
               show_progress: bool = True, overwrite: bool = False) -> list[Path]:
    """Normal-map renders of mesh files: <stem>.png (the views side by side), or <stem>.gif with turntable."""
    from gdna_cli.api import render_strip
    from gdna_cli.fileio import file_sha256, output_set
    from gdna_cli.formats.meshes import read_mesh
    from gdna_cli.render import save_png, select_platform, view_yaws

    if not meshes:
        raise GdnaError("give at least one mesh file")
    n_views = views if views is not None else (TURNTABLE_VIEWS if turntable else 2)
    if n_views < 1:
        raise GdnaError(f"--views {n_views}: must be at least 1")
    if size < MIN_RENDER_SIZE or size > MAX_RENDER_SIZE:
        raise GdnaError(f"--size {size}: must be {MIN_RENDER_SIZE} to {MAX_RENDER_SIZE} pixels")
    if n_views > MAX_VIEWS:
        raise GdnaError(f"--views {n_views}: at most {MAX_VIEWS}")
    stems = [Path(m).stem for m in meshes]
    dup = next((s for s in stems if stems.count(s) > 1), None)
    if dup is not None:
        raise GdnaError(f"two meshes are named {dup!r}: their renders would overwrite each other")
    loaded = [read_mesh(m) for m in meshes]  # every input checked before the output folder exists
    select_platform()  # fail early, with the package names, when no offscreen OpenGL works
    yaws = view_yaws(n_views)
    ext = "gif" if turntable else "png"
    settings = {"meshes": [Path(m).name for m in meshes], "meshes_sha256": [file_sha256(m) for m in meshes],
                "views": n_views, "size": size, "turntable": turntable}
    written = []
    with output_set(out, "render", settings, overwrite=overwrite, planned=[f"{s}.{ext}" for s in stems]) as outs, \
            progress_bar(show_progress) as bar:
        task = bar.add_task("render", total=len(meshes)) if bar is not None else None
        for (v, f, n), stem in zip(loaded, stems):
            maps = render_strip(v, f, n, yaws, size)
            if turntable:
                written.append(write_gif(outs.dir / f"{stem}.gif", maps, TURNTABLE_FRAME_S))
            else:
                labels = [f"{y:g} deg" for y in yaws] if n_views > 1 else None
                written.append(save_png(outs.dir / f"{stem}.png", side_by_side(maps, labels) if n_views > 1 else maps[0]))
            _advance(bar, task)
    return outs.final(written)


# --------------------------------------------------------------------------------------
# gdna sample
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class SampleRequest:
    model: Path
    count: int
    out: Path
    seed: int = 0
    resolution: int = 256
    pose: str | None = None
    fmt: str = "ply"
    truncation: float | None = None
    prior: str = "pca"  # --prior: one of formats.modelfile.LATENT_PRIORS
    render: bool = True
    shard: str | None = None
    betas: object | None = None  # (6,) or None: drawn from the training betas
    device: str | None = None
    bf16: bool | None = None  # None: where the hardware has native bf16 (inference.native_bf16)
    size: int = 512
    overwrite: bool = False  # replace another run's outputs in out (see fileio.output_set)
    same: str | None = None  # "shape" / "detail": --same-shape / --same-detail (inference.pair_indices)
    detail: bool = True  # False: --no-detail, the coarse normals of a model with a detail network
    normals: str = "grid"  # --normals: InferenceConfig.normals


def run_sample(req: SampleRequest, show_progress: bool = True) -> list[Path]:
    """Sample avatars (see :func:`gdna_cli.inference.sample_avatar`) and write them, their renders and extras.

    Per sample k (written by shard k mod n): avatar_<k>.ply; with --format glb avatar_<k>.glb (rigged, animated
    by --pose when given); with --pose and ply/obj, avatar_<k>_<pose>/frame_0000.<fmt> ...; without --pose and
    obj, avatar_<k>.obj (canonical). Unless rendering is off: avatar_<k>.png (front, back) and, for an unsharded
    run, contact_sheet.png.
    """
    from gdna_cli.api import inference_config, iter_samples, load_model, render_strip
    from gdna_cli.devices import choose_device
    from gdna_cli.fileio import ensure_output_dir, output_set
    from gdna_cli.formats.avatar import write_avatar
    from gdna_cli.formats.gltf import write_glb
    from gdna_cli.formats.meshes import write_mesh
    from gdna_cli.formats.modelfile import check_prior, default_model_path
    from gdna_cli.inference import check_truncation, parse_shard, shard_indices
    from gdna_cli.render import save_png, select_platform

    fmt = check_format(req.fmt)
    if req.count < 1:
        raise GdnaError(f"--count {req.count}: must be at least 1")
    check_truncation(req.truncation)
    check_prior(req.prior)
    device = choose_device(req.device)
    config = inference_config(req.resolution, req.bf16, device, req.normals)
    shard = parse_shard(req.shard)
    model_path = req.model if req.model is not None else default_model_path()
    if model_path is None:
        raise GdnaError("--model is required: this install ships no default model (train one with gdna train)")
    model = load_model(model_path, device)
    from gdna_cli.inference import check_detail_options

    check_detail_options(model.modelfile, req.same, req.detail)
    seq = None
    if req.pose is not None:
        from gdna_cli.formats.poses import load_pose

        seq = load_pose(req.pose, rig=model.rig, bone_names=model.bone_names)
    if req.render:
        select_platform()
    written: list[Path] = []
    renders: list[tuple[str, np.ndarray]] = []
    todo = shard_indices(req.count, shard)
    extra = ".glb" if fmt == "glb" else f"_{pose_label(req.pose)}" if seq is not None else ".obj" if fmt == "obj" else None
    planned = [f"avatar_{k:03d}{e}" for k in todo for e in (".ply", extra, ".png" if req.render else None) if e]
    planned += ["contact_sheet.png"] if req.render and shard[1] == 1 else []
    settings = {"seed": req.seed, "count": req.count, "model_id": model.model_id, "resolution": req.resolution,
                "pose": req.pose, "format": fmt, "truncation": req.truncation, "render": req.render,
                "size": req.size if req.render else None,
                "betas": None if req.betas is None else [float(b) for b in np.asarray(req.betas).ravel()],
                "bf16": config.bf16, "device": device.type}
    if req.same is not None:  # only when given: the settings of earlier runs stay as they were
        settings["same"] = req.same
    if not req.detail:
        settings["detail"] = False
    if req.normals != "grid":
        settings["normals"] = req.normals
    if req.prior != "pca":
        settings["prior"] = req.prior
    with output_set(req.out, "sample", settings, overwrite=req.overwrite, planned=planned,
                    shard=f"{shard[0]}/{shard[1]}" if shard[1] > 1 else None,
                    info={"model_path": str(Path(model_path).resolve())}) as outs:
        with progress_bar(show_progress) as bar:
            task = bar.add_task("sample", total=len(todo)) if bar is not None else None
            for k, avatar in iter_samples(model, todo, req.seed, config=config, truncation=req.truncation, betas=req.betas,
                                          same=req.same, detail=req.detail, prior=req.prior):
                stem = f"avatar_{k:03d}"
                written.append(write_avatar(outs.dir / f"{stem}.ply", avatar))
                if fmt == "glb":
                    pose_args = (seq.rotvec, seq.transl, seq.fps) if seq is not None else (None, None, 30.0)
                    written.append(write_glb(outs.dir / f"{stem}.glb", avatar, *pose_args))
                elif seq is not None:
                    folder = ensure_output_dir(outs.dir / f"{stem}_{pose_label(req.pose)}")
                    written += write_posed_frames(avatar, seq, folder, fmt, show_progress=False)
                elif fmt == "obj":
                    written.append(write_mesh(outs.dir / f"{stem}.obj", avatar.vertices, avatar.faces, avatar.normals))
                if req.render:
                    strip = side_by_side(render_strip(avatar.vertices, avatar.faces, avatar.normals, FRONT_BACK, req.size))
                    written.append(save_png(outs.dir / f"{stem}.png", strip))
                    renders.append((stem, strip))
                _advance(bar, task)
        if req.render and shard[1] == 1 and renders:
            from gdna_cli.render import contact_sheet

            written.append(save_png(outs.dir / "contact_sheet.png",
                                    contact_sheet([r for _, r in renders], [s for s, _ in renders])))
    return outs.final(written)
