"""The work behind ``gdna fit --body-only``: one scan -> body.ply, body.npz, metrics.json,
overlay.png; a folder of scans -> params next to each scan (dataset layout)."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from gdna_cli.errors import GdnaError
from gdna_cli.fit.config import AXES, UNITS, RegistrationConfig
from gdna_cli.fit.scan import SCAN_EXTENSIONS, RawScan, axis_vector, load_scan, nearest_axis, notice

BODY_FORMAT_VERSION = 1


@dataclasses.dataclass
class Registration:
    """A finished registration, nothing written yet.

    body_scan: (V, 3) fitted body in the scan frame and units; body_norm: (V, 3) in the
    normalised frame; faces: (F, 3); params: dataset-contract params in the normalised frame;
    scan_to_normalised: (4, 4) similarity x_n = M x; metrics: what metrics.json holds.
    """

    scan: RawScan
    body_scan: np.ndarray
    body_norm: np.ndarray
    faces: np.ndarray
    betas: np.ndarray
    rotvec: np.ndarray
    transl: np.ndarray
    scan_to_normalised: np.ndarray
    metrics: dict
    # betas, rotvec, transl of the body refitted with its betas inside a model's training range (register_loaded's
    # ``betas_within``), where the registration's lie outside it; None: the registration's own serve.
    within: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def start_params(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The betas (6,), rotvec (J, 3) and transl (3,) a model's fit starts from (normalised frame)."""
        return self.within if self.within is not None else (self.betas, self.rotvec, self.transl)


def format_betas(betas: np.ndarray) -> str:
    """Betas (6,) as a short bracketed list, two decimals each."""
    return "[" + ", ".join(f"{float(b):.2f}" for b in betas) + "]"


def check_choice(value: str, choices, flag: str) -> str:
    if value not in choices:
        raise GdnaError(f"{flag} {value!r}: choose {', '.join(choices)}")
    return value


def check_output_dir(path: Path) -> None:
    """Refuse an output folder that cannot be made or written, before any work (creates nothing)."""
    import os

    if path.exists():
        if not path.is_dir():
            raise GdnaError(f"{path}: not a folder")
        if not os.access(path, os.W_OK):
            raise GdnaError(f"{path}: output folder is not writable")
        return
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise GdnaError(f"{path}: cannot create the output folder ({parent} is not a writable folder)")


def register_scan(path: Path, *, units: str = "auto", up: str = "auto", front: str = "auto",
                  config: RegistrationConfig = RegistrationConfig(), device: str | None = None,
                  log: Callable[[str], None] = notice) -> Registration:
    """Register the body model to one scan file (see gdna_cli.fit.register)."""
    check_choices(units, up, front)
    del device  # the registration runs on the CPU (KD-trees); the body model is built there
    start = time.perf_counter()
    return register_loaded(load_scan(path, config), units=units, up=up, front=front, config=config, log=log,
                           start=start)


def check_choices(units: str, up: str, front: str) -> None:
    check_choice(units, ("auto", *UNITS, "free"), "--units")
    check_choice(up, ("auto", *AXES), "--up")
    check_choice(front, ("auto", *AXES), "--front")


def register_loaded(scan: RawScan, *, units: str = "auto", up: str = "auto", front: str = "auto",
                    config: RegistrationConfig = RegistrationConfig(), log: Callable[[str], None] = notice,
                    start: float | None = None, progress: Callable[[str, float, str], None] | None = None,
                    betas_within: tuple[np.ndarray, np.ndarray] | None = None) -> Registration:
    """Register the body model to a loaded scan (:func:`load_scan`, :func:`scan_from_arrays`).

    ``start``: the :func:`time.perf_counter` the reported seconds count from (default: now);
    ``progress(stage name, best loss, best start)`` after each stage of the optimisation.
    ``betas_within`` (low, high), each (6,): where the registered betas lie outside that range, the body is also
    refitted with them inside it (:func:`gdna_cli.fit.register.refine_within`) into ``Registration.within``; the
    registration itself (the body, its metrics) is unchanged.
    """
    from gdna_cli.body import load_body_model
    from gdna_cli.fit import register as reg

    check_choices(units, up, front)
    start = time.perf_counter() if start is None else start
    path = scan.path
    for line in scan.notices:
        log(line)
    body = load_body_model("cpu")
    problem = reg.prepare(scan, body, config, units=units, up=up, front=front,
                          start_poses=reg.start_poses(body, config))
    log(f"{path.name}: units {problem.units} ({problem.scale:g} m per unit{', fitted' if problem.units == 'free' else ''}"
        f"{', guessed' if units == 'auto' else ''}); {len(problem.hyp_labels)} starts; "
        f"{problem.outliers} stray points set aside")
    fit = reg.register(body, problem, config, progress)
    verts_w = reg.fitted_vertices(body, fit).numpy()
    up_axis = up if up != "auto" else nearest_axis(fit.rot[:, 2].numpy())
    front_axis = front if front != "auto" else perpendicular_axis(-fit.rot[:, 1].numpy(), up_axis)
    perm = normalising_rotation(up_axis, front_axis)
    rotvec, transl, s_f = reg.normalised_params(body, fit, problem, perm)
    body_scan = verts_w / problem.scale + problem.centre
    body_norm = (s_f * body_scan) @ perm.T
    faces = body.faces.numpy()
    s2b, b2s = one_way_distances(problem, verts_w, faces, scan)
    units_name = problem.units
    metres_per_unit = s_f
    log(f"{path.name}: up {up_axis}{' (guessed)' if up == 'auto' else ''}, front {front_axis}"
        f"{' (guessed)' if front == 'auto' else ''}; best start: {fit.label}")
    m = np.eye(4)
    m[:3, :3] = s_f * perm
    metrics = {
        "format_version": BODY_FORMAT_VERSION,
        "scan": str(path),
        "scan_to_body_mean_m": round(float(s2b), 6),
        "body_to_scan_mean_m": round(float(b2s), 6),
        "seconds": round(time.perf_counter() - start, 2),
        "units": units_name,
        "metres_per_unit": float(metres_per_unit),
        "units_guessed": units == "auto",
        "up": up_axis,
        "up_guessed": up == "auto",
        "front": front_axis,
        "front_guessed": front == "auto",
        "start": fit.label,
        "loss": round(fit.loss, 6),
        "stray_points": problem.outliers,
        "stage_seconds": fit.stage_seconds,
        "notices": list(scan.notices),
    }
    within = None
    if betas_within is not None:
        low, high = (torch.as_tensor(np.asarray(b), dtype=torch.float32) for b in betas_within)
        if bool(((fit.betas < low) | (fit.betas > high)).any()):
            moved = reg.refine_within(body, problem, config, fit, low, high)
            w_rotvec, w_transl, _ = reg.normalised_params(body, moved, problem, perm)
            within = (moved.betas.numpy(), w_rotvec, w_transl)
            log(f"{path.name}: betas {format_betas(fit.betas.numpy())} lie outside the model's training range; "
                f"its fit starts from the body refitted within it ({format_betas(moved.betas.numpy())})")
    return Registration(scan, body_scan.astype(np.float32), body_norm.astype(np.float32), faces,
                        fit.betas.numpy(), rotvec, transl, m.astype(np.float32), metrics, within)


def perpendicular_axis(direction: np.ndarray, up_axis: str) -> str:
    """The signed coordinate axis nearest a direction (3,) among those perpendicular to up_axis."""
    u = axis_vector(up_axis)
    d = direction - (direction @ u) * u
    d[np.abs(u) > 0] = 0.0
    return nearest_axis(d)


def normalising_rotation(up_axis: str, front_axis: str) -> np.ndarray:
    """(3, 3) signed permutation P: P up = +Z, P front = -Y."""
    up, front = axis_vector(up_axis), axis_vector(front_axis)
    if abs(up @ front) > 0:
        raise GdnaError(f"--front {front_axis} must be perpendicular to --up {up_axis}")
    return np.stack([np.cross(-front, up), -front, up])


def one_way_distances(problem, verts_w: np.ndarray, faces: np.ndarray, scan: RawScan) -> tuple[float, float]:
    """Mean scan-to-body and body-to-scan distances (metres) in the working frame."""
    from scipy.spatial import cKDTree

    from gdna_cli.evaluate.chamfer import point_to_mesh

    pts = problem.points.numpy()
    s2b = point_to_mesh(pts, verts_w, faces).mean()
    if scan.faces is not None:
        b2s = point_to_mesh(verts_w, (scan.vertices - problem.centre) * problem.scale, scan.faces).mean()
    else:
        b2s = cKDTree(pts).query(verts_w, workers=1)[0].mean()
    return float(s2b) * 1.0, float(b2s)


def params_arrays(reg: Registration) -> dict:
    """body.npz contents: the dataset params plus the frame transform."""
    from gdna_cli.body import RIG
    from gdna_cli.formats.params import PARAMS_FORMAT_VERSION

    return dict(format_version=np.int64(PARAMS_FORMAT_VERSION), rig=np.str_(RIG),
                betas=np.asarray(reg.betas, np.float32), rotvec=np.asarray(reg.rotvec, np.float32),
                transl=np.asarray(reg.transl, np.float32),
                scan_to_normalised=np.asarray(reg.scan_to_normalised, np.float32),
                units=np.str_(reg.metrics["units"]), up=np.str_(reg.metrics["up"]), front=np.str_(reg.metrics["front"]))


def write_registration(reg: Registration, out: Path, *, overlay: bool = True) -> list[Path]:
    """Write body.ply, body.npz, metrics.json and overlay.png to out; all or none."""
    from gdna_cli.fileio import atomic_output, ensure_output_dir
    from gdna_cli.formats.meshes import write_mesh
    from gdna_cli.formats.params import write_npz_deterministic
    from gdna_cli.render import save_png

    image = None
    if overlay:
        from gdna_cli.fit.overlay import overlay_image

        m = reg.scan_to_normalised.astype(np.float64)
        image = overlay_image(reg.scan.vertices @ m[:3, :3].T, reg.scan.faces, reg.body_norm, reg.faces)
    ensure_output_dir(out)
    written: list[Path] = []
    try:
        written.append(write_mesh(out / "body.ply", reg.body_scan, reg.faces))
        written.append(write_npz_deterministic(out / "body.npz", params_arrays(reg)))
        with atomic_output(out / "metrics.json") as tmp:
            tmp.write_text(json.dumps(reg.metrics, indent=2) + "\n")
        written.append(out / "metrics.json")
        if image is not None:
            written.append(save_png(out / "overlay.png", image))
    except BaseException:
        for p in written:
            p.unlink(missing_ok=True)
        raise
    return written


# --------------------------------------------------------------------------------------
# Folders
# --------------------------------------------------------------------------------------


def folder_scans(folder: Path) -> list[Path]:
    """Scan files of a folder: FOLDER/scans/* when it exists (dataset layout), else FOLDER/*."""
    base = folder / "scans" if (folder / "scans").is_dir() else folder
    return sorted(p for p in base.iterdir() if p.is_file() and p.suffix.lower().lstrip(".") in SCAN_EXTENSIONS
                  and not p.name.startswith("."))


def scan_frame_params(reg: Registration) -> tuple[np.ndarray, np.ndarray]:
    """The params expressed in the scan's own frame (scan in metres): rotvec (J, 3), transl (3,).

    With x_n = P x and the body at [R | t] in the normalised frame, it is at [P^T R | P^T t] in
    the scan frame; the root carries both.
    """
    from gdna_cli.body import load_body_model
    from gdna_cli.rotations import matrix_to_rotvec, rotvec_to_matrix

    body = load_body_model("cpu")
    p = torch.tensor(reg.scan_to_normalised[:3, :3], dtype=torch.float32)
    h0 = body.rest(torch.tensor(reg.betas)[None]).joints[0, 0]
    r_n = rotvec_to_matrix(torch.tensor(reg.rotvec[0]))
    t_n = torch.tensor(reg.transl) + h0 - r_n @ h0
    r_s, t_s = p.T @ r_n, p.T @ t_n
    rotvec = reg.rotvec.copy()
    rotvec[0] = matrix_to_rotvec(r_s).numpy()
    return rotvec, (t_s - h0 + r_s @ h0).numpy()


def register_folder(folder: Path, *, units: str = "auto", up: str = "auto", front: str = "auto",
                    config: RegistrationConfig = RegistrationConfig(), show_progress: bool = True) -> dict:
    """Register every scan of a folder and write ``<id>.npz`` params next to each (dataset layout).

    Scans that already have params are kept (the params are the cache). A scan not in metres is
    skipped with a line: its params cannot describe it in its own frame (the contract is metres).
    Per-scan metrics go to ``<id>.fit.json``. Returns counts.
    """
    from gdna_cli.body import RIG
    from gdna_cli.formats.params import ScanParams, write_params
    from gdna_cli.progress import advance, progress_bar

    scans = folder_scans(folder)
    if not scans:
        raise GdnaError(f"{folder}: no scan files ({', '.join(SCAN_EXTENSIONS)})")
    done = kept = skipped = 0
    messages: list[str] = []
    with progress_bar(show_progress) as bar:
        task = bar.add_task("fit --body-only", total=len(scans)) if bar is not None else None
        for path in scans:
            target = path.with_suffix(".npz")
            if target.exists():
                kept += 1
            else:
                try:
                    reg = register_scan(path, units=units, up=up, front=front, config=config, log=lambda m: None)
                    if abs(reg.metrics["metres_per_unit"] - 1.0) > 1e-6:
                        raise GdnaError(f"{path.name}: in {reg.metrics['units']}, not metres; convert it first "
                                        f"(gdna fit --body-only {path} --out DIR gives the transform)")
                    rotvec, transl = scan_frame_params(reg)
                    write_params(target, ScanParams(RIG, reg.betas, rotvec, transl))
                    from gdna_cli.fileio import atomic_output

                    with atomic_output(path.with_suffix(".fit.json")) as tmp:
                        tmp.write_text(json.dumps(reg.metrics, indent=2) + "\n")
                    done += 1
                except GdnaError as exc:
                    skipped += 1
                    messages.append(str(exc))
            advance(bar, task)
    for m in messages:
        notice(f"skipped: {m}")
    return {"registered": done, "already": kept, "skipped": skipped, "total": len(scans)}
