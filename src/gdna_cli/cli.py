"""The ``gdna`` command line. Thin: parse, validate, call one function, print what was written.

Heavy modules (torch, anny, pyrender) are imported inside the commands so that
``gdna --help`` stays instant. Known user errors (:class:`GdnaError`) become one line on
stderr and exit code 2.
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable
from pathlib import Path

import typer

from gdna_cli.errors import GdnaError, TrainingStopped

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130

def _parser_exceptions() -> tuple[tuple[type, ...], tuple[type, ...]]:
    """The command-line parser's usage-error and abort types: Typer's own (it vendors click) and click's."""
    usage = [t for t in (getattr(typer, "TyperException", None),) if t is not None]
    aborts = [typer.Abort]
    try:
        import click

        usage.append(click.exceptions.ClickException)
        aborts.append(click.exceptions.Abort)
    except ImportError:
        pass
    return tuple(usage), tuple(aborts)


class OneLineErrors(typer.core.TyperGroup):
    """Usage errors (a missing option, a value out of range) as one line and exit code 2, like every other error."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        usage_errors, aborts = _parser_exceptions()
        try:
            code = super().main(args=args, prog_name=prog_name, complete_var=complete_var, standalone_mode=False,
                                **extra)
        except usage_errors as exc:
            ctx = getattr(exc, "ctx", None)
            where = f"{ctx.command_path}: " if ctx is not None else ""
            typer.echo(f"gdna: error: {where}{exc.format_message()}", err=True)
            code = EXIT_USER_ERROR
        except aborts:
            typer.echo("gdna: interrupted", err=True)
            code = EXIT_INTERRUPTED
        if not standalone_mode:
            return code
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(
    name="gdna",
    cls=OneLineErrors,
    help="Generative detailed neural avatars (gDNA) on the free Anny body model: "
    "make training scans, train, sample avatars, repose, fit scans and render normal maps.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
poses_app = typer.Typer(
    help="The pose library and pose files: list, inspect, and convert between .npz and BVH.",
    invoke_without_command=True,
    context_settings={"help_option_names": ["-h", "--help"]},
)
app.add_typer(poses_app, name="poses")
eval_app = typer.Typer(
    help="Evaluate a model: generation (samples against held-out people), detail (normal maps against held-out "
    "scans), fit (scans fitted, against --body-only).",
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},
)
app.add_typer(eval_app, name="eval")


def fail(message: str) -> None:
    typer.echo(f"gdna: error: {message}", err=True)
    raise typer.Exit(EXIT_USER_ERROR)


def user_errors(func: Callable) -> Callable:
    """Turn GdnaError into one line and exit code 2; Ctrl-C into a short message.

    Library warnings raised on the way are held back: a command that ends in a user error prints
    only its one line; one that succeeds shows them after it is done.
    """

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        import warnings

        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("default")
                result = func(*args, **kwargs)
            for w in caught:
                warnings.showwarning(w.message, w.category, w.filename, w.lineno)
            return result
        except GdnaError as exc:
            fail(str(exc))
        except TrainingStopped as exc:
            typer.echo(f"gdna: {exc}", err=True)
            raise typer.Exit(EXIT_INTERRUPTED) from None
        except KeyboardInterrupt:
            typer.echo("gdna: interrupted", err=True)
            raise typer.Exit(EXIT_INTERRUPTED) from None

    return wrapper


@app.command()
@user_errors
def synth(
    out: Path = typer.Option(..., "--out", "-o", help="Dataset folder to create (or resume)."),
    subjects: int = typer.Option(8, "--subjects", "-n", min=1, help="Number of people."),
    poses_per_subject: int = typer.Option(2, "--poses-per-subject", "-k", min=1, help="Posed scans per person."),
    seed: int = typer.Option(0, "--seed", min=0, help="Random seed (>= 0): the same seed gives the same bytes."),
    workers: int = typer.Option(2, "--workers", "-w", min=1, help="Worker processes."),
    val_fraction: float = typer.Option(0.1, "--val-fraction", min=0.0, max=0.9, help="Share of the subjects in the val "
                                       "split (0: none; a training set can be held out with another --seed instead)."),
    test_fraction: float = typer.Option(0.1, "--test-fraction", min=0.0, max=0.9, help="Share of the subjects in the "
                                        "test split (0: none). gdna train uses only the train split."),
    solid_loose: bool = typer.Option(True, "--solid-loose/--hollow-loose", help="Skirts, dresses and long coats "
                                     "filled between the cloth and the legs, as scans of real people come out where "
                                     "no camera sees under a hem (default); or 1-2 cm cloth walls with air inside, as "
                                     "datasets made before 2026-12-25 were."),
) -> None:
    """Make clothed, posed, watertight synthetic training scans with body parameters and GT.

    Re-running with the same settings resumes: finished subjects are skipped (other split fractions only rewrite
    dataset.json's splits).
    """
    import dataclasses

    from gdna_cli.data.synth import SynthConfig, synthesize

    if val_fraction + test_fraction >= 1.0:
        fail(f"--val-fraction {val_fraction} and --test-fraction {test_fraction} leave no subject for training")
    base = SynthConfig()
    config = dataclasses.replace(base, split_fractions=(val_fraction, test_fraction),
                                 outfit=dataclasses.replace(base.outfit, solid_loose=solid_loose))
    result = synthesize(out, subjects, poses_per_subject, seed=seed, workers=workers, config=config)
    typer.echo(
        f"wrote {out} ({subjects * poses_per_subject} scans of {subjects} subjects; {result['done']} subjects made, "
        f"{result['skipped']} already there; {result['seconds_per_subject']:.1f} s per subject)"
    )


@app.command()
@user_errors
def train(
    data: Path = typer.Argument(..., help="Dataset folder (scans/ with params; see docs/formats.md)."),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder: checkpoint, logs, loss plot, model.pt, metrics.json "
                             "(the detail stage: detail.pt and model.pt, the stage-one model with the detail network; "
                             "with --stage all in RUN/detail)."),
    config: str = typer.Option("cpu-small", "--config", "-c", help="Preset (cpu-small, paper) or a TOML file."),
    stage: str = typer.Option("coarse", "--stage", help="coarse (shape, skinning, warp), detail (the normal network, "
                              "from a stage-one --model) or all (both, the detail stage in OUT/detail)."),
    max_steps: int | None = typer.Option(None, "--max-steps", min=1, help="Stop after this many steps (default: the "
                                         "config's; with --stage all, each stage's)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its checkpoint."),
    device: str | None = typer.Option(None, "--device", help="cpu or cuda (default: cuda when present)."),
    model: Path | None = typer.Option(None, "--model", "-m", help="--stage detail: the stage-one model file (or its "
                                      "run folder) whose frozen coarse networks the detail stage starts from."),
    no_adversarial: bool = typer.Option(False, "--no-adversarial", help="Detail stage without the GAN loss (the ablation)."),
) -> None:
    """Train the model on a dataset folder: stage one (coarse shape, skinning, body-size warp), the detail stage, or both."""
    from gdna_cli.config import load_config

    if device is not None:
        from gdna_cli.devices import choose_device

        choose_device(device)

    if stage not in ("coarse", "detail", "all"):
        fail(f"--stage {stage!r}: choose coarse, detail or all")
    if stage == "detail" and model is None:
        fail("--stage detail needs --model: the stage-one model file (RUN/model.pt) or its run folder")
    if stage != "detail" and model is not None:
        fail(f"--model is for --stage detail (--stage {stage} trains stage one itself)")
    if stage == "coarse" and no_adversarial:
        fail("--no-adversarial is for --stage detail or all")
    if not data.is_dir():
        fail(f"{data}: no such dataset folder")
    cfg = load_config(config)
    if no_adversarial:
        import dataclasses

        cfg = dataclasses.replace(cfg, detail=dataclasses.replace(cfg.detail, adversarial=False))
    if stage in ("coarse", "all"):
        from gdna_cli.train.loop import train as run_training

        coarse_done = stage == "all" and resume and (out / "metrics.json").is_file() and (out / "model.pt").is_file()
        if not coarse_done:
            metrics = run_training(data, out, cfg, max_steps=max_steps, resume=resume, device=device)
            if metrics and "rank" not in metrics:  # other ranks of a distributed run return only their digest
                typer.echo(f"wrote {out}/model.pt, metrics.json, log.jsonl, loss.png: " + _metric_line(metrics))
    if stage in ("detail", "all"):
        from gdna_cli.train.detail import train_detail

        detail_out = out if stage == "detail" else out / "detail"
        detail_resume = resume if stage == "detail" else resume and (detail_out / "checkpoint.pt").is_file()
        metrics = train_detail(data, detail_out, cfg, model if stage == "detail" else out / "model.pt",
                               max_steps=max_steps, resume=detail_resume, device=device)
        if metrics and "rank" not in metrics:
            typer.echo(f"wrote {detail_out}/model.pt (with detail), detail.pt, metrics.json, log.jsonl, loss.png, preview.png: "
                       + _metric_line(metrics))


def _metric_line(metrics: dict) -> str:
    return ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in metrics.items())


@app.command()
@user_errors
def sample(
    model: Path | None = typer.Option(
        None, "--model", "-m", help="Model file written by gdna train (RUN/model.pt). Default: the model "
        "shipped with gdna-cli, when this install has one (see gdna_cli/assets/models/README.md)."),
    count: int = typer.Option(..., "--count", "-n", help="Number of avatars (at least 1)."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for avatar_000.ply, renders and extras."),
    seed: int = typer.Option(0, "--seed", min=0, help="Random seed (>= 0): the same seed gives the same avatars."),
    resolution: int = typer.Option(256, "--resolution", help="Mesh resolution along the canonical box's longest side "
                                   "(8 x a power of two; MISE from 8)."),
    pose: str | None = typer.Option(None, "--pose", help="Also pose every avatar: a pose file, BVH or library name."),
    fmt: str = typer.Option("ply", "--format", help="ply|obj|glb: posed meshes with --pose (one per frame); glb "
                            "writes avatar_000.glb, rigged (animated with --pose)."),
    truncation: float | None = typer.Option(None, "--truncation", help="Truncate the latent draws to |eps| <= T "
                                               "standard deviations (e.g. 1.5: less variety, fewer failures)."),
    prior: str = typer.Option("pca", "--prior", help="Where the latent codes are drawn: pca, the Gaussian in the span "
                              "of the training codes (the default); mixture, Gaussian kernels around the training "
                              "codes in that span with their covariance (more distinct outfits, closer to the "
                              "training people; docs/runs/v6); diagonal, the per-dimension Gaussian of model files "
                              "before version 2."),
    no_render: bool = typer.Option(False, "--no-render", help="Write no normal-map renders (avatar PNGs, contact sheet)."),
    shard: str | None = typer.Option(None, "--shard", help="i/n: write only samples k with k mod n = i, so n "
                                        "machines together write one run's output."),
    betas: str | None = typer.Option(
        None, "--betas", help="Body shape of every avatar, 6 comma-separated values in [0, 1] (gender, age, muscle, "
        "weight, height, proportions). Default: drawn from the training subjects' distribution."),
    device: str | None = typer.Option(None, "--device", help="cpu or cuda (default: cuda when present)."),
    bf16: bool | None = typer.Option(None, "--bf16/--no-bf16", help="bf16 autocast for the occupancy queries. "
                                        "Default: on where the hardware has native bf16 (CPUs with AMX or AVX512-BF16, "
                                        "CUDA GPUs that support it): 1.2x faster here, meshes within 0.3 mm "
                                        "(benchmarks/sample.py). --no-bf16 for float32 everywhere."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the outputs of another run (other settings) "
                                   "in --out as a whole; without it such a folder is refused."),
    same_shape: bool = typer.Option(False, "--same-shape", help="Every avatar gets the shape (z_shape and body shape) of "
                                    "sample 0 of --seed and its own detail code: --count avatars of identical geometry "
                                    "with different wrinkles. Needs a model with a detail network."),
    same_detail: bool = typer.Option(False, "--same-detail", help="Every avatar gets the detail code of sample 0 of "
                                     "--seed and its own shape. Needs a model with a detail network."),
    no_detail: bool = typer.Option(False, "--no-detail", help="A model with a detail network: write the coarse normals "
                                   "(the occupancy gradient) instead of the detailed ones; the same geometry."),
    normals: str = typer.Option("grid", "--normals", help="Where the coarse vertex normals come from: grid (central "
                                "differences of the meshing grid, no extra network queries) or field (the occupancy "
                                "network's gradient by autograd at every vertex: 1.8 s more per avatar at 256^3 on a "
                                "2-core CPU, with the network's blocky texture)."),
) -> None:
    """Sample new avatars from a trained model: rigged canonical avatar files, renders, posed meshes.

    With a model that has a detail network (RUN/model.pt of gdna train --stage detail) every avatar's vertex
    normals are the detailed ones, drawn with their own code z_detail.
    """
    from gdna_cli.commands import SampleRequest, run_sample

    if same_shape and same_detail:
        fail("--same-shape and --same-detail: give one (the other varies)")
    parsed = parse_betas(betas)[0].numpy() if betas is not None else None
    same = "shape" if same_shape else "detail" if same_detail else None
    written = run_sample(SampleRequest(model=model, count=count, out=out, seed=seed, resolution=resolution, pose=pose,
                                       fmt=fmt, truncation=truncation, prior=prior, render=not no_render, shard=shard,
                                       betas=parsed, device=device, bf16=bf16, overwrite=overwrite, same=same,
                                       detail=not no_detail, normals=normals))
    avatars = [p for p in written if p.suffix == ".ply" and p.parent == out]
    names = ("" if not avatars else f" ({avatars[0].name})" if len(avatars) == 1
             else f" ({avatars[0].name} ... {avatars[-1].name})")
    typer.echo(f"wrote {len(written)} file{'s' * (len(written) != 1)} to {out}: {len(avatars)} "
               f"avatar{'s' * (len(avatars) != 1)}{names}"
               + (", renders and contact_sheet.png" if any(p.name == "contact_sheet.png" for p in written) else ""))


@app.command()
@user_errors
def repose(
    avatar: Path = typer.Argument(..., help="An avatar file (.ply) written by gdna sample or gdna fit."),
    pose: str = typer.Option(..., "--pose", "-p", help="A pose file (.npz), a CMU BVH file or a library name (gdna poses)."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for frame_0000.ply ... or the .glb."),
    frames: str | None = typer.Option(None, "--frames", help="Frames to use, a:b:step (Python slice)."),
    fmt: str = typer.Option("ply", "--format", help="ply|obj: one mesh per frame; glb: one rigged, animated file."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the outputs of another run (other settings) "
                                   "in --out as a whole; without it such a folder is refused."),
) -> None:
    """Repose an avatar file to a pose, a BVH clip or a library motion (linear blend skinning; no network)."""
    from gdna_cli.commands import run_repose

    written, seq = run_repose(avatar, pose, out, frames=frames, fmt=fmt, overwrite=overwrite)
    if len(written) == 1:
        typer.echo(f"wrote {written[0]} ({seq.num_frames} frames at {seq.fps:g} fps)")
    else:
        typer.echo(f"wrote {len(written)} meshes to {out} ({written[0].name} ... {written[-1].name}, {seq.fps:g} fps)")


@app.command()
@user_errors
def fit(
    scan: Path = typer.Argument(..., help="A scan (ply, obj, glb, off, stl, xyz; mesh or point cloud, any units and "
                                "orientation), or a folder of scans (FOLDER/scans/* or FOLDER/*)."),
    body_only: bool = typer.Option(False, "--body-only", help="Register the body model only (betas, pose, "
                                   "orientation, units), without fitting the generative model."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Folder for fitted.ply, avatar.ply, body.ply, body.npz, "
                                       "metrics.json, overlay.png (with --body-only: body.* , metrics.json, "
                                       "overlay.png). A folder of scans: OUT/<id>/ per scan (resumable); with "
                                       "--body-only <id>.npz next to each scan instead."),
    model: Path | None = typer.Option(None, "--model", "-m", help="Model file (RUN/model.pt). Default: the shipped "
                                         "model."),
    units: str = typer.Option("auto", "--units", help="auto|m|cm|mm|in|free: scan units (auto: from the extent, "
                              "a person 0.5-2.5 m tall; free: a fitted scale)."),
    up: str = typer.Option("auto", "--up", help="auto|x|y|z|-x|-y|-z: the scan's up axis."),
    front: str = typer.Option("auto", "--front", help="auto|x|y|z|-x|-y|-z: the axis the person faces."),
    no_overlay: bool = typer.Option(False, "--no-overlay", help="Write no overlay.png (no renderer needed)."),
    device: str | None = typer.Option(None, "--device", help="cpu or cuda for the latent fit (default: cuda when "
                                         "present); the registration runs on the CPU."),
) -> None:
    """Fit the model to a raw scan: the body registration, then the shape code, betas and pose (--body-only: the
    registration alone)."""
    if body_only:
        return _fit_body_only(scan, out, units, up, front, no_overlay)
    from gdna_cli.api import load_model
    from gdna_cli.fit.command import check_choices, check_output_dir
    from gdna_cli.fit.full import StageBars, fit_folder, fit_loaded, summary_line, write_fit
    from gdna_cli.fit.scan import load_scan
    from gdna_cli.progress import progress_bar

    check_choices(units, up, front)
    if out is None:
        fail("--out DIR is required")
    check_output_dir(out)
    start = time.perf_counter()
    raw = None if scan.is_dir() else load_scan(scan)  # a bad scan is refused before the model loads
    loaded = load_model(model, device)
    if raw is None:
        counts = fit_folder(scan, out, loaded.modelfile, loaded.model_id, units=units, up=up, front=front,
                            overlay=not no_overlay)
        poor = sum(bool(m.get("poor_fit")) for m in counts["metrics"].values())
        typer.echo(f"fitted {counts['fitted']} of {counts['total']} scans in {scan} into {out}/<id>/ "
                   f"({counts['already']} already fitted, {counts['skipped']} skipped, {poor} poor fits)")
        return
    with progress_bar(True, transient=True) as bar:
        result = fit_loaded(raw, loaded.modelfile, loaded.model_id, units=units, up=up, front=front,
                            bars=StageBars(bar), start=start)
    written = write_fit(result, out, overlay=not no_overlay)
    m = result.metrics
    typer.echo(f"wrote {', '.join(p.name for p in written)} to {out}: units {m['units']}, up {m['up']}, "
               f"front {m['front']}; {summary_line(m)}")


def _fit_body_only(scan: Path, out: Path | None, units: str, up: str, front: str, no_overlay: bool) -> None:
    """gdna fit --body-only: the registration alone."""
    import torch

    # The registration's torch side is small batched tensors: one thread is as fast (measured with py-spy on the
    # 2-core machine); its KD-tree work runs on fit.register.KD_THREADS threads of its own.
    torch.set_num_threads(1)
    from gdna_cli.fit.command import check_output_dir, register_folder, register_scan, write_registration

    if scan.is_dir():
        if out is not None:
            fail("--out is for one scan; a folder gets its params next to each scan")
        counts = register_folder(scan, units=units, up=up, front=front)
        typer.echo(f"registered {counts['registered']} of {counts['total']} scans in {scan} "
                   f"({counts['already']} already had params, {counts['skipped']} skipped); wrote <id>.npz next to each")
        return
    if out is None:
        fail("--out DIR is required for one scan")
    check_output_dir(out)
    reg = register_scan(scan, units=units, up=up, front=front)
    written = write_registration(reg, out, overlay=not no_overlay)
    m = reg.metrics
    typer.echo(f"wrote {', '.join(str(p) for p in written)}: units {m['units']}, up {m['up']}, front {m['front']}, "
               f"scan-to-body {m['scan_to_body_mean_m'] * 1000:.1f} mm, body-to-scan {m['body_to_scan_mean_m'] * 1000:.1f} mm, "
               f"{m['seconds']:.1f} s")


@app.command()
@user_errors
def render(
    meshes: list[Path] = typer.Argument(..., help="Mesh files: avatar .ply (stored normals) or any mesh trimesh reads."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for <name>.png (or <name>.gif with --turntable)."),
    views: int | None = typer.Option(None, "--views", help="Evenly spaced views from the front: 1, 2 (front, back; "
                                        "the default), 4 or any N; a turntable's frames (default 36)."),
    size: int = typer.Option(512, "--size", help="Image side in pixels."),
    turntable: bool = typer.Option(False, "--turntable", help="Write an animated GIF turning around the mesh."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the outputs of another run (other settings) "
                                   "in --out as a whole; without it such a folder is refused."),
) -> None:
    """Render meshes as camera-space normal maps (orthographic, framed on the body; gDNA's colours)."""
    from gdna_cli.commands import run_render

    written = run_render(meshes, out, views=views, size=size, turntable=turntable, overwrite=overwrite)
    typer.echo(f"wrote {len(written)} renders to {out}: " + ", ".join(p.name for p in written[:8])
               + (" ..." if len(written) > 8 else ""))


# --------------------------------------------------------------------------------------
# gdna poses
# --------------------------------------------------------------------------------------


@poses_app.callback()
@user_errors
def poses_main(ctx: typer.Context) -> None:
    """List the pose library when called without a subcommand."""
    if ctx.invoked_subcommand is None:
        list_poses()


@poses_app.command("list")
@user_errors
def list_poses() -> None:
    """List the built-in poses: name, frames, frame rate and source."""
    from rich.console import Console
    from rich.table import Table

    from gdna_cli.formats.poses import library_dir, library_names, read_pose_npz

    table = Table(title=f"Pose library ({library_dir()})", title_justify="left")
    for col in ("name", "frames", "fps", "source"):
        table.add_column(col, overflow="fold")
    for name in library_names():
        seq = read_pose_npz(library_dir() / f"{name}.npz")
        table.add_row(name, str(seq.num_frames), f"{seq.fps:g}", seq.source)
    Console().print(table)
    typer.echo("Use a name anywhere a pose file is taken, e.g. --pose walk.")


@poses_app.command("info")
@user_errors
def pose_info(pose: str = typer.Argument(..., help="A pose file (.npz or .bvh) or a library name.")) -> None:
    """Check a pose file and print what is in it."""
    from gdna_cli.formats.poses import load_pose, resolve_pose_path

    path = resolve_pose_path(pose)
    seq = load_pose(pose)
    typer.echo(f"{path}\n  rig {seq.rig}, {len(seq.bone_names)} bones, {seq.num_frames} frames at {seq.fps:g} fps"
               f" ({seq.num_frames / seq.fps:.2f} s)\n  source: {seq.source or '-'}")


@poses_app.command("convert")
@user_errors
def convert_pose(
    src: str = typer.Argument(..., help="Input: a pose .npz, a CMU-skeleton .bvh, or a library name."),
    out: Path = typer.Argument(..., help="Output file: .npz (pose file) or .bvh (skeleton-only motion)."),
    frames: str | None = typer.Option(None, "--frames", help="Frames to keep, a:b:step (Python slice)."),
    center: bool = typer.Option(False, "--center/--no-center", help="BVH input: start the clip over the origin."),
    ground: bool = typer.Option(True, "--ground/--no-ground", help="BVH input: put the feet on the floor."),
    betas: str | None = typer.Option(
        None, "--betas", help="Body shape of the skeleton, 6 comma-separated values in [0, 1] "
        "(gender, age, muscle, weight, height, proportions). Default: the neutral body."
    ),
) -> None:
    """Convert between pose files and BVH (import retargets CMU motion onto the rig)."""
    from gdna_cli.formats.bvh import RigSkeleton, bvh_to_pose, pose_to_bvh
    from gdna_cli.formats.poses import load_pose, resolve_pose_path, write_pose_npz

    suffix = out.suffix.lower()
    if suffix not in (".npz", ".bvh"):
        fail(f"{out}: output must end in .npz or .bvh")
    rig = RigSkeleton.from_body(parse_betas(betas)) if betas is not None else None
    path = resolve_pose_path(src)
    if path.suffix.lower() == ".bvh":
        seq = bvh_to_pose(path, center=center, ground=ground, rig=rig)
    else:
        seq = load_pose(path)
    seq = seq.frames(frames)
    if suffix == ".npz":
        write_pose_npz(out, seq)
    else:
        pose_to_bvh(seq, out, rig=rig)
    typer.echo(f"wrote {out} ({seq.num_frames} frames at {seq.fps:g} fps)")


# --------------------------------------------------------------------------------------
# gdna eval
# --------------------------------------------------------------------------------------


@eval_app.command("generation")
@user_errors
def eval_generation(
    heldout: Path = typer.Argument(..., help="Held-out dataset folder with GT canonical meshes (gt/*.npz, as gdna synth "
                                   "writes), never trained on."),
    model: Path | None = typer.Option(None, "--model", "-m", help="Model file (RUN/model.pt). Default: the shipped model."),
    count: int = typer.Option(..., "--count", "-n", help="Number of samples (at least 2)."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for generation.json and contact_sheet.png."),
    train_data: Path | None = typer.Option(None, "--train-data", help="The training dataset folder (gt/*.npz): its "
                                              "people against the held-out set are the real-vs-real reference row."),
    train_count: int | None = typer.Option(None, "--train-count", help="Training people in the reference row, the first "
                                           "in file-name order (default: as many as --count, so that both rows compare "
                                           "sets of one size; 0: all)."),
    seed: int = typer.Option(0, "--seed", help="Random seed of the samples (as gdna sample) and of their surface points."),
    resolution: int = typer.Option(256, "--resolution", help="Mesh resolution of the samples (8 x a power of two)."),
    truncation: float | None = typer.Option(None, "--truncation", help="Truncate the latent draws to |eps| <= T "
                                               "standard deviations, as gdna sample."),
    prior: str = typer.Option("pca", "--prior", help="pca: the Gaussian in the span of the training codes (gdna "
                              "sample's default); mixture: Gaussian kernels around the training codes in that span, "
                              "with their covariance; diagonal: the per-dimension Gaussian it drew from before model "
                              "files version 2."),
    device: str | None = typer.Option(None, "--device", help="cpu or cuda (default: cuda when present)."),
    bf16: bool | None = typer.Option(None, "--bf16/--no-bf16", help="bf16 autocast for the occupancy queries "
                                        "(default: where the hardware has native bf16, as gdna sample)."),
    no_render: bool = typer.Option(False, "--no-render", help="Write no contact sheet (no renderer needed)."),
    size: int = typer.Option(256, "--size", help="Side of each contact-sheet image in pixels."),
) -> None:
    """Sample N people and compare them with held-out people: spread, MMD-CD, COV-CD, 1-NNA-CD (PointFlow protocol)."""
    from rich.console import Console

    from gdna_cli.evaluate.generation_command import RESULT_NAME, GenerationRequest, result_table, run_generation

    doc = run_generation(GenerationRequest(heldout=heldout, out=out, count=count, model=model, train_data=train_data,
                                           train_count=train_count,
                                           seed=seed, resolution=resolution, truncation=truncation, prior=prior,
                                           device=device, bf16=bf16, render=not no_render, size=size))
    Console().print(result_table(doc))
    typer.echo(f"wrote {out / RESULT_NAME}" + (f" and {out / doc['contact_sheet']}" if doc["contact_sheet"] else ""))


@eval_app.command("detail")
@user_errors
def eval_detail(
    heldout: Path = typer.Argument(..., help="Held-out dataset folder (scans with body params), never trained on."),
    model: Path | None = typer.Option(None, "--model", "-m", help="The stage-one model file (default: the shipped one)."),
    detail: list[Path] = typer.Option([], "--detail", "-d", help="A detail file (RUN/detail.pt of gdna train --stage "
                                      "detail on that model); repeat for several rows (with and without --no-adversarial)."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for detail.json and contact_sheet.png."),
    seed: int = typer.Option(0, "--seed", min=0, help="Random seed of the latent draws."),
    views: int = typer.Option(4, "--views", min=1, help="Evenly spaced cached views per held-out scan to render."),
    resolution: int = typer.Option(128, "--resolution", min=8, help="Map side in pixels (must divide the cached maps')."),
    patch: int = typer.Option(8, "--patch", min=4, help="Side of the fully-foreground patches both metrics look at."),
    supersample: int = typer.Option(1, "--supersample", min=1, help="Samples per pixel side for both maps: raycast at "
                                    "resolution x this and average the blocks, and average as many of the cached real "
                                    "pixels (1: one ray and one cached pixel per map pixel)."),
    device: str | None = typer.Option(None, "--device", help="cpu or cuda (default: cuda when present)."),
    no_render: bool = typer.Option(False, "--no-render", help="Write no contact sheet."),
) -> None:
    """Normal maps of samples (in the held-out scans' shapes, poses and views) against the scans' real maps:
    spectrum distance and two-sample accuracy for coarse normals and for each detail file."""
    from rich.console import Console

    from gdna_cli.evaluate.detail_command import RESULT_NAME, DetailEvalRequest, result_table, run_detail_eval

    doc = run_detail_eval(DetailEvalRequest(heldout=heldout, out=out, details=list(detail), model=model, seed=seed,
                                            views=views, resolution=resolution, patch=patch, device=device,
                                            supersample=supersample, render=not no_render))
    Console().print(result_table(doc))
    typer.echo(f"wrote {out / RESULT_NAME}" + ("" if no_render else f" and {out / 'contact_sheet.png'}"))


@eval_app.command("fit")
@user_errors
def eval_fit(
    data: Path = typer.Argument(..., help="Dataset folder (DATA/scans/*, as gdna synth writes it); the params next to "
                                "the scans are not read."),
    model: Path | None = typer.Option(None, "--model", "-m", help="Model file (RUN/model.pt). Default: the shipped model."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Folder for each scan's fit (OUT/<id>/, kept on re-runs) "
                                       "and fit_eval.json. Without it nothing is written."),
    limit: int | None = typer.Option(None, "--limit", "-n", help="Fit only the first N scans (by name)."),
    device: str | None = typer.Option(None, "--device", help="cpu or cuda for the latent fit (default: cuda when present)."),
    no_overlay: bool = typer.Option(False, "--no-overlay", help="Write no overlay.png per scan."),
) -> None:
    """Fit every scan of a dataset and compare the full fit with --body-only: mean and median of each metric."""
    from rich.console import Console

    from gdna_cli.evaluate.fit_command import RESULT_NAME, FitEvalRequest, result_table, run_fit_eval

    doc = run_fit_eval(FitEvalRequest(data=data, out=out, model=model, limit=limit, device=device,
                                      overlay=not no_overlay))
    Console().print(result_table(doc))
    if out is not None:
        typer.echo(f"wrote {out / RESULT_NAME} and {doc['scans']} fits in {out}/<id>/")


def parse_betas(text: str):
    """'0.5,0.5,0.5,0.5,0.5,0.5' -> validated (1, 6) tensor."""
    from gdna_cli.body import check_betas

    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise GdnaError(f"--betas {text!r}: expected comma-separated numbers") from None
    return check_betas(values, name="--betas")


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:  # outside any command (e.g. while importing)
        typer.echo("gdna: interrupted", err=True)
        sys.exit(EXIT_INTERRUPTED)


if __name__ == "__main__":
    main()
