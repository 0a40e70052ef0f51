"""The work behind ``gdna fit SCAN --out DIR`` (without ``--body-only``): the body registration, then
the latent fit (:mod:`gdna_cli.fit.latent`), the fitted avatar meshed and posed, metrics and files.

Outputs of one scan (all or none):

- ``fitted.ply``: the posed fitted surface in the scan's own frame and units (the canonical avatar
  meshed by MISE and reposed by its skinning weights, mapped back through the registration's
  normalisation);
- ``avatar.ply``: the canonical rigged avatar (``gdna repose DIR/avatar.ply --pose walk`` works on it);
- ``body.ply``, ``body.npz``: the registration, as ``--body-only`` writes them;
- ``overlay.png``: scan, fit and fit over scan, front and side;
- ``metrics.json`` (written last): distances each way in metres and scan units, normal
  consistency and F-score at 1 cm for the fit and for the registered body alone, seconds per
  stage, and ``poor_fit`` with its reasons.

A folder of scans fits each into ``DIR/<id>/``; a scan whose ``metrics.json`` exists is kept.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from gdna_cli.errors import GdnaError
from gdna_cli.fit.command import Registration, register_loaded
from gdna_cli.fit.config import RegistrationConfig
from gdna_cli.fit.latent import MEAN_LABEL, LatentFit, LatentFitConfig
from gdna_cli.fit.scan import RawScan, inlier_mask, notice

FIT_FORMAT_VERSION = 1
METRICS_NAME = "metrics.json"
# The files of one fitted scan; metrics.json last (a folder's fits are resumed by it).
FIT_FILES = ("fitted.ply", "avatar.ply", "body.ply", "body.npz", "overlay.png", METRICS_NAME)


@dataclasses.dataclass
class _Attempt:
    """One latent fit of a scan, meshed and measured (fit_loaded may make two)."""

    latent: LatentFit
    detail_fit: object
    avatar: object
    fitted_norm: np.ndarray
    normals_norm: np.ndarray
    faces: np.ndarray
    fit_metrics: dict
    reasons: list
    other_metrics: dict | None  # the other surface's (LatentFitConfig.fitted_surface), measured alike


@dataclasses.dataclass
class FittedScan:
    """A finished full fit, nothing written yet.

    fitted_scan, fitted_normals_scan: (V, 3) posed fitted surface in the scan's frame and units;
    fitted_norm: (V, 3) the same in the normalised frame (metres, Z up, facing -Y); faces: (F, 3);
    avatar: the canonical rigged avatar; metrics: what metrics.json holds.
    """

    registration: Registration
    latent: LatentFit
    avatar: object
    fitted_norm: np.ndarray
    fitted_scan: np.ndarray
    fitted_normals_scan: np.ndarray
    faces: np.ndarray
    metrics: dict

    @property
    def poor(self) -> bool:
        return bool(self.metrics["poor_fit"])


class StageBars:
    """One rich progress task per stage on a shared bar (``bar`` None: silent)."""

    def __init__(self, bar):
        self.bar = bar
        self.tasks: dict[str, int] = {}

    def start(self, name: str, total: int) -> None:
        if self.bar is not None:
            self.tasks[name] = self.bar.add_task(name, total=total)

    def advance(self, name: str, steps: int = 1) -> None:
        if self.bar is not None and name in self.tasks:
            self.bar.advance(self.tasks[name], steps)


@contextlib.contextmanager
def torch_threads(count: int):
    """Run a block with ``count`` torch threads, then restore the previous count."""
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# --------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------


def to_normalised(reg: Registration, points: np.ndarray) -> np.ndarray:
    """Scan-frame points (N, 3) -> the normalised frame: x_n = M x (M = s P, no translation)."""
    return points @ reg.scan_to_normalised[:3, :3].astype(np.float64).T


def to_scan(reg: Registration, points: np.ndarray, normals: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray | None]:
    """Normalised points (N, 3) (and unit normals) -> the scan's frame and units."""
    m = reg.scan_to_normalised[:3, :3].astype(np.float64)
    pts = points @ np.linalg.inv(m).T
    if normals is None:
        return pts, None
    rot = m / np.cbrt(np.linalg.det(m))  # the signed permutation P (det +1)
    return pts, normals @ rot  # P^T n, row-wise


# --------------------------------------------------------------------------------------
# Stages
# --------------------------------------------------------------------------------------


def labelled_points(reg: Registration, config: LatentFitConfig, registration_config: RegistrationConfig,
                    rng: np.random.Generator, log: Callable[[str], None] = notice):
    """The scan's labelled points in the normalised frame (:func:`gdna_cli.fit.targets.scan_targets`),
    less those farther than ``config.max_body_distance`` from the registered body, and the labels of
    space away from the scan (:class:`gdna_cli.fit.targets.SpaceLabels`; None without probes)."""
    from scipy.spatial import cKDTree

    from gdna_cli.fit.targets import LabelledPoints, SpaceLabels, is_closed, scan_targets

    vertices = to_normalised(reg, reg.scan.vertices)
    body = reg.body_norm.astype(np.float64)
    labelled, surface = scan_targets(vertices, reg.scan.faces, body, reg.faces, config, rng)
    space = None
    if config.probe_points > 0:
        space = SpaceLabels(vertices, reg.scan.faces, is_closed(reg.scan.faces, config),
                            surface[cKDTree(body).query(surface, workers=1)[0] <= config.max_body_distance],
                            body, reg.faces, config.probe_free_distance, config.probe_label_spacing,
                            config.box_padding)
    near = cKDTree(body).query(labelled.points, workers=1)[0] <= config.max_body_distance
    if near.mean() < config.poor_found:
        log(f"{reg.scan.path.name}: {100 * (1 - near.mean()):.0f}% of the scan lies farther than "
               f"{config.max_body_distance:g} m from the registered body; left out of the fit")
    if near.sum() < registration_config.min_points:
        raise GdnaError(f"{reg.scan.path.name}: almost nothing of the scan lies near the registered body; "
                        f"is it a person?")
    return LabelledPoints(labelled.points[near], labelled.labels[near], labelled.kind), space


def make_fitted_avatar(modelfile, body, fit: LatentFit, config: LatentFitConfig, model_id: str, scan_name: str,
                       z_detail: np.ndarray | None = None):
    """The canonical rigged avatar of a latent fit (MISE at ``config.resolution``; as ``gdna sample`` makes them).

    z_detail: the fitted detail code (fit.detail) of a model with a detail network (None: the prior's mean).
    """
    from gdna_cli import __version__
    from gdna_cli.formats.avatar import NORMALS_COARSE, NORMALS_DETAIL, make_avatar
    from gdna_cli.inference import InferenceConfig, canonical_mesh, mise_steps

    inference = InferenceConfig(resolution=config.resolution)
    mise_steps(inference)
    device = modelfile.model.box_min.device
    betas = torch.as_tensor(fit.betas, dtype=torch.float32)[None]
    fitted = z_detail is not None
    if z_detail is None:
        z_detail = np.asarray(modelfile.prior("pca")["z_detail"]["mean"], np.float32)
    detail = (modelfile.detail.normal_net, z_detail) if modelfile.detail is not None else None
    mesh = canonical_mesh(modelfile.model, betas.to(device), torch.as_tensor(fit.z_shape, dtype=torch.float32,
                                                                          device=device)[None], inference, detail=detail)
    with torch.no_grad():
        rest = body.rest(betas)
        a_c = body.canonical_transforms(rest.joints)
    return make_avatar(
        mesh.vertices, mesh.faces, mesh.normals, mesh.weights, bone_names=body.bone_names, parents=body.parents,
        rest_joints=rest.joints[0].numpy(), canonical_transforms=a_c[0].numpy(), betas=fit.betas, z_shape=fit.z_shape,
        z_detail=z_detail, model_id=model_id, rig=modelfile.rig,
        provenance={"gdna_cli": __version__, "fitted_to": scan_name, "start": fit.label, "loss": round(fit.loss, 6),
                    "resolution": config.resolution, "mise_queries": int(mesh.stats.queries),
                    "normals": ("detail network at the fitted z_detail" if fitted else
                                "detail network at the prior's mean z_detail") if detail else "occupancy gradient",
                    "body_model": modelfile.body_model},
        name=f"fit of {scan_name}", normals_source=NORMALS_DETAIL if detail else NORMALS_COARSE,
    )


def posed_fitted_surface(modelfile, body, fit: LatentFit, reposed: np.ndarray, config: LatentFitConfig
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fitted posed surface by MISE of the posed occupancy through the deformer (``inference.posed_surface``) at
    the fit's code, betas and pose, over the box of the reposed avatar's vertices (V, 3) grown by
    ``config.posed_box_padding``, at ``config.resolution``. Returns vertices (V', 3), unit vertex normals (V', 3)
    (the mesh's: ``inference.mesh_normals``) and faces (F', 3)."""
    from gdna_cli.fit.latent import canonical_to_posed
    from gdna_cli.inference import InferenceConfig, mesh_normals, posed_surface

    device = modelfile.model.box_min.device
    betas = torch.as_tensor(fit.betas, dtype=torch.float32)[None]
    with torch.no_grad():
        joints = body.rest(betas).joints
        transforms = canonical_to_posed(body, joints, torch.as_tensor(fit.rotvec, dtype=torch.float32)[None],
                                        torch.as_tensor(fit.transl, dtype=torch.float32)[None])
    z = torch.as_tensor(fit.z_shape, dtype=torch.float32, device=device)[None]
    pad = config.posed_box_padding
    verts, faces, _ = posed_surface(modelfile.model, betas.to(device), z, transforms.to(device), reposed.min(0) - pad,
                                    reposed.max(0) + pad, InferenceConfig(resolution=config.resolution))
    if len(faces) == 0:
        raise GdnaError("the fitted model has no posed surface")
    return verts, mesh_normals(verts, faces).astype(np.float64), faces


def scan_samples(reg: Registration, count: int, registration_config: RegistrationConfig, rng: np.random.Generator):
    """Inlier area-uniform samples of the scan (meshes) or a subset of its points (clouds), normalised frame."""
    from gdna_cli.evaluate.surface import SurfaceSamples, mesh_samples
    from gdna_cli.fit.targets import point_cloud_normals

    vertices = to_normalised(reg, reg.scan.vertices)
    if reg.scan.faces is not None:
        samples = mesh_samples(vertices, reg.scan.faces, count, rng)
    else:
        pick = rng.choice(len(vertices), min(count, len(vertices)), replace=False)
        normals = point_cloud_normals(vertices, LatentFitConfig.normal_neighbours)
        samples = SurfaceSamples(vertices[pick], normals[pick])
    keep = inlier_mask(samples.points, registration_config.outlier_neighbours, registration_config.outlier_factor)
    return SurfaceSamples(samples.points[keep], samples.normals[keep]), vertices


def poor_fit_reasons(fit_metrics: dict, latent: LatentFit, config: LatentFitConfig, prior_dims: int,
                     body_metrics: dict | None = None) -> list[str]:
    """Why a fit is poor (empty: it is not), one short clause each. body_metrics: the registered body's distances
    to the same scan samples (the ``--body-only`` answer); a fit farther from the scan than it both ways is poor."""
    reasons = []
    for key, what in (("scan_to_fit_mean_m", "scan-to-fit"), ("fit_to_scan_mean_m", "fit-to-scan")):
        if fit_metrics[key] > config.poor_distance_m:
            reasons.append(f"{what} distance {fit_metrics[key] * 1000:.1f} mm > {config.poor_distance_m * 1000:g} mm")
    if fit_metrics["fscore"] < config.poor_fscore:
        reasons.append(f"F-score at 1 cm {fit_metrics['fscore']:.2f} < {config.poor_fscore:g}")
    found = latent.history[-1]["found"][0] if latent.history else 1.0
    if found < config.poor_found:
        reasons.append(f"only {100 * found:.0f}% of the scan's points have a correspondence in the model")
    bounded = 0 < config.max_code_sd < config.poor_code_sd
    if prior_dims and bounded and latent.code_sd >= config.max_code_sd - CODE_BOUND_TOLERANCE:
        reasons.append(f"the shape code ran to its bound ({config.max_code_sd:g} prior sd from the mean): the model "
                       "holds no person like this one")
    elif prior_dims and latent.code_sd > config.poor_code_sd:
        reasons.append(f"the shape code lies {latent.code_sd:.1f} prior sd from the mean (> {config.poor_code_sd:g}): "
                       f"unlike the people the model was trained on")
    keys = ("scan_to_fit_mean_m", "fit_to_scan_mean_m")
    if body_metrics is not None and all(fit_metrics[k] > body_metrics[k] + config.poor_versus_body_m for k in keys):
        reasons.append("farther from the scan both ways than the registered body alone (scan-to-fit "
                       f"{fit_metrics[keys[0]] * 1000:.1f} against {body_metrics[keys[0]] * 1000:.1f} mm, fit-to-scan "
                       f"{fit_metrics[keys[1]] * 1000:.1f} against {body_metrics[keys[1]] * 1000:.1f} mm): body.ply "
                       "may serve better")
    return reasons


# A code within this many prior sd (per direction) of LatentFitConfig.max_code_sd has run to the bound: the bound
# scales codes back exactly onto it, so its rounding is all that separates them.
CODE_BOUND_TOLERANCE = 1e-3


def training_betas_range(modelfile, margin: float | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The lowest and highest betas (6,) of the model's training scans, widened by ``margin`` and kept within
    Anny's 0 to 1 (None for ``margin`` None: no range)."""
    if margin is None:
        return None
    betas = modelfile.train_betas.detach().cpu().double().numpy()
    low = np.clip(betas.min(0) - margin, 0.0, 1.0)
    high = np.clip(betas.max(0) + margin, 0.0, 1.0)
    return low.astype(np.float32), high.astype(np.float32)


def fit_loaded(scan: RawScan, modelfile, model_id: str, *, units: str = "auto", up: str = "auto", front: str = "auto",
               registration_config: RegistrationConfig = RegistrationConfig(),
               config: LatentFitConfig = LatentFitConfig(), log: Callable[[str], None] = notice,
               bars: StageBars | None = None, start: float | None = None) -> FittedScan:
    """Register, fit the latent code, mesh and measure one loaded scan (see the module docstring)."""
    from gdna_cli.body import load_body_model
    from gdna_cli.evaluate.surface import compare_surfaces
    from gdna_cli.fit.latent import fit_latent
    from gdna_cli.formats.avatar import repose

    start = time.perf_counter() if start is None else start
    bars = bars or StageBars(None)
    seconds: dict[str, float] = {}
    cpu: dict[str, float] = {}
    clock, cpu_clock, cpu_start = time.perf_counter(), time.process_time(), time.process_time()

    def lap(name: str) -> None:
        nonlocal clock, cpu_clock
        now, cpu_now = time.perf_counter(), time.process_time()
        seconds[name] = round(now - clock, 2)
        cpu[name] = round(cpu_now - cpu_clock, 2)
        clock, cpu_clock = now, cpu_now

    betas_range = training_betas_range(modelfile, config.training_betas_margin)
    bars.start("register", registration_config.stage_count)
    with torch_threads(1):  # small tensors: one torch thread is as fast; the KD-trees have their own (fit.register)
        reg = register_loaded(scan, units=units, up=up, front=front, config=registration_config, log=log, start=start,
                              progress=lambda *a: bars.advance("register"), betas_within=betas_range)
    lap("register")
    rng = np.random.default_rng(config.seed)
    body = load_body_model("cpu")
    labelled, space = labelled_points(reg, config, registration_config, rng, log)
    lap("targets")
    # the metric samples come first (the latent fit draws from its own seeded streams, so they are the same draw)
    samples, scan_norm = scan_samples(reg, config.metric_samples, registration_config, rng)
    scan_mesh = None if reg.scan.faces is None else (scan_norm, reg.scan.faces)
    mpu = float(reg.metrics["metres_per_unit"])
    body_m = compare_surfaces(samples, scan_mesh, reg.body_norm.astype(np.float64), reg.faces,
                              config.metric_samples, rng, mpu)
    prior_dims = int(modelfile.prior("pca")["z_shape"]["scale"].numel())

    def attempt(cfg: LatentFitConfig, tag: str = "") -> _Attempt:
        bars.start("fit latent" + tag, cfg.rounds)
        latent = fit_latent(modelfile, body, labelled.points, labelled.labels, *reg.start_params(), cfg,
                            progress=lambda r, n, loss: bars.advance("fit latent" + tag), space=space,
                            betas_range=betas_range)
        lap("latent" + tag)
        detail_fit = None
        if modelfile.detail is not None:
            from gdna_cli.fit.detail import DetailFitConfig, fit_detail_code

            detail_config = DetailFitConfig()
            picked, _ = scan_samples(reg, detail_config.points, registration_config, np.random.default_rng(detail_config.seed))
            detail_fit = fit_detail_code(modelfile, body, latent.z_shape, latent.betas, latent.rotvec, latent.transl,
                                         picked.points, picked.normals, detail_config)
            lap("detail" + tag)
        bars.start("mesh" + tag, 1)
        avatar = make_fitted_avatar(modelfile, body, latent, cfg, model_id, scan.path.name,
                                    None if detail_fit is None else detail_fit.z_detail)
        posed_v, posed_n = repose(avatar, latent.rotvec[None], latent.transl[None])
        reposed = (posed_v[0].astype(np.float64), posed_n[0].astype(np.float64), avatar.faces)
        posed = posed_fitted_surface(modelfile, body, latent, reposed[0], cfg)
        bars.advance("mesh" + tag)
        lap("mesh" + tag)
        bars.start("metrics" + tag, 1)
        chosen, other = (posed, reposed) if cfg.fitted_surface == "posed" else (reposed, posed)
        fit_m = compare_surfaces(samples, scan_mesh, chosen[0], chosen[2], cfg.metric_samples, rng, mpu)
        other_m = compare_surfaces(samples, scan_mesh, other[0], other[2], cfg.metric_samples, rng, mpu)
        bars.advance("metrics" + tag)
        lap("metrics" + tag)
        return _Attempt(latent, detail_fit, avatar, chosen[0], chosen[1], chosen[2], fit_m,
                        poor_fit_reasons(fit_m, latent, cfg, prior_dims, body_m), other_m)

    first = best = attempt(config)
    retried = None
    if first.reasons and config.retry_poor_from_mean and first.latent.label != MEAN_LABEL:
        log(f"{scan.path.name}: poor fit from {first.latent.label}; fitting again from the prior mean")
        again = attempt(dataclasses.replace(config, nearest_codes=0), " (again)")
        keep = again.fit_metrics["chamfer_m"] < first.fit_metrics["chamfer_m"]
        best = again if keep else first
        retried = {"kept": "again" if keep else "first", "start": again.latent.label, "fit": again.fit_metrics,
                   "poor_fit_reasons": again.reasons, "first_start": first.latent.label, "first_fit": first.fit_metrics,
                   "first_poor_fit_reasons": first.reasons}
    latent, detail_fit, avatar, fit_m, reasons = best.latent, best.detail_fit, best.avatar, best.fit_metrics, best.reasons
    fitted_norm, normals_norm, faces = best.fitted_norm, best.normals_norm, best.faces
    fitted_scan, normals_scan = to_scan(reg, fitted_norm, normals_norm)
    seconds["total"] = round(time.perf_counter() - start, 2)
    cpu["total"] = round(time.process_time() - cpu_start, 2)
    metrics = {
        "format_version": FIT_FORMAT_VERSION,
        "scan": str(scan.path),
        "model": model_id,
        "units": reg.metrics["units"],
        "metres_per_unit": mpu,
        "up": reg.metrics["up"],
        "front": reg.metrics["front"],
        "targets": labelled.kind,
        "fit": fit_m,
        "fitted_surface": config.fitted_surface,
        # the same fit's other surface, measured on the same scan samples ("posed": MISE through the deformer;
        # "reposed": the canonical avatar reposed by its vertex weights)
        "fit_other_surface": best.other_metrics,
        "body_only": body_m,
        "poor_fit": bool(reasons),
        "poor_fit_reasons": reasons,
        "seconds": seconds,
        # CPU seconds of this process per stage (all threads): the wall time of an otherwise idle machine at
        # one thread; on a loaded machine the wall seconds above grow, these do not.
        "cpu_seconds": cpu,
        "latent": {"start": latent.label, "loss": round(latent.loss, 6), "code_sd": round(latent.code_sd, 3),
                   "points": int(len(labelled.points)), "rounds": latent.history, "retry": retried,
                   # the betas the fit started from, and whether the registration's were moved into the model's
                   # training range first (LatentFitConfig.training_betas_margin)
                   "start_betas": [round(float(b), 6) for b in reg.start_params()[0]],
                   "betas_moved_within": reg.within is not None,
                   "betas": [round(float(b), 6) for b in latent.betas]},
        "registration": reg.metrics,
        "notices": list(scan.notices),
    }
    if detail_fit is not None:  # a model with a detail network: the z_detail fit (fit.detail)
        metrics["detail"] = detail_fit.metrics()
    if reasons:
        log(f"{scan.path.name}: poor fit: {'; '.join(reasons)}")
    return FittedScan(reg, latent, avatar, fitted_norm.astype(np.float32), fitted_scan.astype(np.float32),
                      normals_scan.astype(np.float32), faces, metrics)


def fit_scan(path: Path, modelfile, model_id: str, *, units: str = "auto", up: str = "auto", front: str = "auto",
             registration_config: RegistrationConfig = RegistrationConfig(),
             config: LatentFitConfig = LatentFitConfig(), log: Callable[[str], None] = notice,
             bars: StageBars | None = None) -> FittedScan:
    """:func:`fit_loaded` of a scan file (bad input: one-line ScanError before any work)."""
    from gdna_cli.fit.command import check_choices
    from gdna_cli.fit.scan import load_scan

    check_choices(units, up, front)
    start = time.perf_counter()
    return fit_loaded(load_scan(path, registration_config), modelfile, model_id, units=units, up=up, front=front,
                      registration_config=registration_config, config=config, log=log, bars=bars, start=start)


# --------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------


def write_fit(result: FittedScan, out: Path, *, overlay: bool = True) -> list[Path]:
    """Write the files of the module docstring to ``out``; all or none (metrics.json last)."""
    from gdna_cli.fileio import atomic_output, ensure_output_dir
    from gdna_cli.fit.command import params_arrays
    from gdna_cli.formats.avatar import write_avatar
    from gdna_cli.formats.meshes import write_mesh
    from gdna_cli.formats.params import write_npz_deterministic
    from gdna_cli.render import save_png

    reg = result.registration
    image = None
    if overlay:
        from gdna_cli.fit.overlay import overlay_image

        clock = time.perf_counter()
        image = overlay_image(to_normalised(reg, reg.scan.vertices), reg.scan.faces, result.fitted_norm, result.faces,
                              name="fit", alone=True)
        result.metrics["seconds"]["overlay"] = round(time.perf_counter() - clock, 2)
    ensure_output_dir(out)
    written: list[Path] = []
    try:
        written.append(write_mesh(out / "fitted.ply", result.fitted_scan, result.faces, result.fitted_normals_scan))
        written.append(write_avatar(out / "avatar.ply", result.avatar))
        written.append(write_mesh(out / "body.ply", reg.body_scan, reg.faces))
        written.append(write_npz_deterministic(out / "body.npz", params_arrays(reg)))
        if image is not None:
            written.append(save_png(out / "overlay.png", image))
        with atomic_output(out / METRICS_NAME) as tmp:
            tmp.write_text(json.dumps(result.metrics, indent=2) + "\n")
        written.append(out / METRICS_NAME)
    except BaseException:
        for p in written:
            p.unlink(missing_ok=True)
        raise
    return written


def summary_line(metrics: dict) -> str:
    """One line of a fit's figures (mm in metres; the body-only figures in brackets)."""
    f, b = metrics["fit"], metrics["body_only"]
    line = (f"scan-to-fit {f['scan_to_fit_mean_m'] * 1000:.1f} mm ({b['scan_to_fit_mean_m'] * 1000:.1f} body only), "
            f"fit-to-scan {f['fit_to_scan_mean_m'] * 1000:.1f} mm ({b['fit_to_scan_mean_m'] * 1000:.1f}), "
            f"F-score@1cm {f['fscore']:.2f} ({b['fscore']:.2f}), {metrics['seconds']['total']:.0f} s")
    if metrics["poor_fit"]:
        line += "; POOR FIT: " + "; ".join(metrics["poor_fit_reasons"])
    return line


# --------------------------------------------------------------------------------------
# Folders
# --------------------------------------------------------------------------------------


def fit_folder(folder: Path, out: Path, modelfile, model_id: str, *, units: str = "auto", up: str = "auto",
               front: str = "auto", registration_config: RegistrationConfig = RegistrationConfig(),
               config: LatentFitConfig = LatentFitConfig(), overlay: bool = True, show_progress: bool = True,
               limit: int | None = None, on_done: Callable[[str, dict], None] | None = None) -> dict:
    """Fit every scan of a folder (``FOLDER/scans/*`` or ``FOLDER/*``) into ``out/<id>/``.

    A scan whose ``out/<id>/metrics.json`` exists is kept (resumable); a scan that cannot be fitted
    is skipped with a line. ``on_done(id, metrics)`` for every fitted or kept scan. Returns counts
    and {"metrics": {id: metrics}}.
    """
    from gdna_cli.fit.command import folder_scans
    from gdna_cli.fit.scan import SCAN_EXTENSIONS
    from gdna_cli.progress import progress_bar

    scans = folder_scans(folder)
    if not scans:
        raise GdnaError(f"{folder}: no scan files ({', '.join(SCAN_EXTENSIONS)})")
    scans = scans[:limit] if limit is not None else scans
    stems = [p.stem for p in scans]
    dup = next((s for s in stems if stems.count(s) > 1), None)
    if dup is not None:
        raise GdnaError(f"{folder}: two scans are named {dup!r}; their fits would share {out / dup}")
    done = kept = skipped = 0
    messages: list[str] = []
    results: dict[str, dict] = {}
    with progress_bar(show_progress, transient=True) as bar:
        task = bar.add_task("fit scans", total=len(scans)) if bar is not None else None
        for path in scans:
            target = out / path.stem
            if (target / METRICS_NAME).is_file():
                try:
                    results[path.stem] = json.loads((target / METRICS_NAME).read_text())
                    kept += 1
                except (OSError, ValueError):
                    (target / METRICS_NAME).unlink(missing_ok=True)
            if path.stem not in results:
                bars = StageBars(bar)
                try:
                    result = fit_scan(path, modelfile, model_id, units=units, up=up, front=front,
                                      registration_config=registration_config, config=config, log=lambda m: None,
                                      bars=bars)
                    write_fit(result, target, overlay=overlay)
                    results[path.stem] = result.metrics
                    done += 1
                except GdnaError as exc:
                    skipped += 1
                    messages.append(f"{path.name}: {exc}" if path.name not in str(exc) else str(exc))
                finally:
                    for t in bars.tasks.values():
                        bar.remove_task(t)
            if path.stem in results and on_done is not None:
                on_done(path.stem, results[path.stem])
            if bar is not None:
                bar.advance(task)
    for m in messages:
        notice(f"skipped: {m}")
    return {"fitted": done, "already": kept, "skipped": skipped, "total": len(scans), "metrics": results}
