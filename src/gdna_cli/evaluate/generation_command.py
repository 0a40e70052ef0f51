"""The work behind ``gdna eval generation``: samples of a model against held-out people (issue 17).

N samples of the model (:func:`gdna_cli.inference.sample_avatar`, seeds (seed, k) as ``gdna sample``)
are compared with the GT canonical meshes of a held-out synth set (``HELDOUT/gt/*.npz``, one per
person: the poses of a person share one canonical mesh), and, with ``--train-data``, the training
set's people are compared with the same held-out set as the reference row (what real people
score). Metrics: :mod:`gdna_cli.evaluate.generation`. Writes ``DIR/generation.json`` and
``DIR/contact_sheet.png`` (front normal maps: one held-out person, then the samples).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from gdna_cli.errors import GdnaError
from gdna_cli.evaluate.generation import (
    METRIC_POINTS,
    SPREAD_POINTS,
    generation_metrics,
    mesh_point_set,
    pairwise_chamfer,
    spread,
)
from gdna_cli.progress import advance, progress_bar

RESULT_NAME = "generation.json"
SHEET_NAME = "contact_sheet.png"
SHEET_COLUMNS = 9  # the held-out person and the first 8 samples on the first row
# Point-sampling streams: (seed, set, shape index) with set 0 samples, 1 held-out, 2 training. The real
# sets' points use seed 0 whatever --seed is, so their rows are the same for every run on the same data.
_STREAMS = {"samples": 0, "heldout": 1, "train": 2}
REAL_POINTS_SEED = 0


@dataclasses.dataclass
class GenerationRequest:
    heldout: Path
    out: Path
    count: int
    model: Path | None = None  # None: the shipped default model
    train_data: Path | None = None
    train_count: int | None = None  # training people in the reference row; None: as many as samples, 0: all
    seed: int = 0
    resolution: int = 256
    truncation: float | None = None
    prior: str = "pca"
    device: str | None = None
    bf16: bool | None = None
    render: bool = True
    size: int = 256


@dataclasses.dataclass
class PeopleSet:
    """Canonical meshes of a set: names (n,), vertices [(V, 3)], faces [(F, 3)]."""

    names: list[str]
    vertices: list[np.ndarray]
    faces: list[np.ndarray]


def gt_people(folder: Path, what: str) -> PeopleSet:
    """The distinct GT canonical meshes in ``folder/gt/*.npz`` (synth layout), in file-name order.

    Scans of one person share one canonical mesh: each person counts once, named by its first scan's id.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise GdnaError(f"{folder}: no such {what} folder")
    files = sorted((folder / "gt").glob("*.npz"))
    if not files:
        raise GdnaError(f"{folder}: no GT canonical meshes (gt/*.npz, as gdna synth writes them); canonical fits of "
                        f"users' scans are not built yet")
    seen: set[str] = set()
    people = PeopleSet([], [], [])
    for path in files:
        try:
            with np.load(path) as gt:
                v, f = np.asarray(gt["canonical_vertices"], np.float64), np.asarray(gt["faces"], np.int64)
        except (OSError, KeyError, ValueError) as exc:
            raise GdnaError(f"{path}: not a GT file with canonical_vertices and faces ({type(exc).__name__})") from None
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or f.max() >= len(v):
            raise GdnaError(f"{path}: canonical_vertices {v.shape} and faces {f.shape} are not a triangle mesh")
        key = hashlib.sha256(v.tobytes() + f.tobytes()).hexdigest()
        if key in seen:
            continue
        seen.add(key)
        people.names.append(path.stem)
        people.vertices.append(v)
        people.faces.append(f)
    if len(people.names) < 2:
        raise GdnaError(f"{folder}: {len(people.names)} person in gt/; spread and 1-NNA need at least 2")
    return people


def first_people(people: PeopleSet, n: int) -> PeopleSet:
    """The first ``n`` people in file-name order (all when ``n`` is 0 or not fewer than there are).

    The reference row compares as many training people as there are samples: 1-NNA and COV depend on the sizes
    of the two sets, so rows of different sizes are not comparable. Synth people are independent draws, so the
    first ``n`` are a random subset.
    """
    if n < 0:
        raise GdnaError(f"--train-count {n}: must be 0 (all) or more")
    if n == 0 or n >= len(people.names):
        return people
    if n < 2:
        raise GdnaError(f"--train-count {n}: spread and 1-NNA need at least 2 people")
    return PeopleSet(people.names[:n], people.vertices[:n], people.faces[:n])


def point_sets(people: PeopleSet, seed: int, stream: str) -> tuple[np.ndarray, np.ndarray]:
    """Normalised surface points of every mesh: (n, 4096, 3) for spread and (n, 2048, 3) for the metrics."""
    spread_pts, metric_pts = [], []
    for k, (v, f) in enumerate(zip(people.vertices, people.faces)):
        spread_pts.append(mesh_point_set(v, f, SPREAD_POINTS, seed=[seed, _STREAMS[stream], k, 0]))
        metric_pts.append(mesh_point_set(v, f, METRIC_POINTS, seed=[seed, _STREAMS[stream], k, 1]))
    return np.stack(spread_pts), np.stack(metric_pts)


def _set_row(spread_pts: np.ndarray, metric_pts: np.ndarray, ref_spread: float, ref_metric: np.ndarray, d_rr) -> dict:
    s = spread(spread_pts)
    return {"shapes": len(spread_pts), "spread_x1e3": s, "spread_ratio": s / ref_spread,
            **generation_metrics(metric_pts, ref_metric, d_rr=d_rr)}


def _front_map(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None, size: int) -> np.ndarray:
    from gdna_cli.geometry import vertex_normals
    from gdna_cli.render import render_normal_maps

    v = np.asarray(vertices, np.float64)
    n = vertex_normals(v, faces) if normals is None else np.asarray(normals, np.float64)
    maps, _, _ = render_normal_maps(v, faces, n, [0.0], size, 0.05)
    return maps[0]


def run_generation(req: GenerationRequest, show_progress: bool = True) -> dict:
    """Sample, compare, write generation.json (and contact_sheet.png); returns the JSON document."""

    from gdna_cli.body import load_body_model
    from gdna_cli.fileio import atomic_output, ensure_output_dir
    from gdna_cli.formats.modelfile import check_prior, default_model_path, load_model_file
    from gdna_cli.inference import (
        InferenceConfig,
        check_model_rig,
        check_truncation,
        mise_steps,
        model_id,
        native_bf16,
        sample_avatar,
    )

    if req.count < 2:
        raise GdnaError(f"--count {req.count}: must be at least 2 (spread and 1-NNA compare samples with each other)")
    check_truncation(req.truncation)
    check_prior(req.prior)
    if req.render and req.size < 16:
        raise GdnaError(f"--size {req.size}: must be at least 16 pixels")
    from gdna_cli.devices import choose_device

    device = choose_device(req.device)
    config = InferenceConfig(resolution=req.resolution, bf16=native_bf16(device) if req.bf16 is None else req.bf16)
    mise_steps(config)
    heldout = gt_people(req.heldout, "held-out data")
    train = gt_people(req.train_data, "training data") if req.train_data is not None else None
    if train is not None:
        train = first_people(train, req.count if req.train_count is None else req.train_count)
    model_path = req.model if req.model is not None else default_model_path()
    if model_path is None:
        raise GdnaError("--model is required: this install ships no default model (train one with gdna train)")
    modelfile = load_model_file(model_path, device)
    body = load_body_model()
    check_model_rig(modelfile, body)
    ensure_output_dir(req.out)
    if req.render:
        from gdna_cli.render import select_platform

        select_platform()  # fail early, with the package names, when no offscreen OpenGL works
    identity = model_id(model_path)
    timings: dict[str, float] = {}

    start = time.perf_counter()
    samples = PeopleSet([], [], [])
    sample_normals = []
    with progress_bar(show_progress) as bar:
        task = bar.add_task("sample", total=req.count) if bar is not None else None
        for k in range(req.count):
            avatar = sample_avatar(modelfile, body, k, req.seed, truncation=req.truncation, config=config,
                                   model_identity=identity, prior=req.prior)
            samples.names.append(f"sample {k:03d}")
            samples.vertices.append(np.asarray(avatar.vertices, np.float64))
            samples.faces.append(np.asarray(avatar.faces, np.int64))
            sample_normals.append(avatar.normals)
            advance(bar, task)
    timings["sampling_s"] = time.perf_counter() - start

    start = time.perf_counter()
    steps = 2 + (train is not None) + req.render
    with progress_bar(show_progress) as bar:
        task = bar.add_task("metrics", total=steps) if bar is not None else None
        h_spread_pts, h_metric_pts = point_sets(heldout, REAL_POINTS_SEED, "heldout")
        n_h = len(heldout.names)
        h_spread = spread(h_spread_pts)
        d_rr = pairwise_chamfer(h_metric_pts)
        advance(bar, task)
        s_spread_pts, s_metric_pts = point_sets(samples, req.seed, "samples")
        rows = {"samples": _set_row(s_spread_pts, s_metric_pts, h_spread, h_metric_pts, d_rr)}
        advance(bar, task)
        if train is not None:
            t_spread_pts, t_metric_pts = point_sets(train, REAL_POINTS_SEED, "train")
            rows["train"] = {"path": str(req.train_data), "people": list(train.names),
                             **_set_row(t_spread_pts, t_metric_pts, h_spread, h_metric_pts, d_rr)}
            advance(bar, task)
        timings["metrics_s"] = time.perf_counter() - start
        sheet = None
        if req.render:
            from gdna_cli.render import contact_sheet, save_png

            images = [_front_map(heldout.vertices[0], heldout.faces[0], None, req.size)]
            images += [_front_map(v, f, n, req.size) for v, f, n in zip(samples.vertices, samples.faces, sample_normals)]
            labels = [f"held-out {heldout.names[0]}"] + samples.names
            sheet = save_png(req.out / SHEET_NAME, contact_sheet(images, labels, columns=SHEET_COLUMNS))
            advance(bar, task)

    doc = {
        "model": identity, "model_path": str(model_path), "prior": req.prior, "truncation": req.truncation,
        "seed": req.seed, "resolution": req.resolution, "count": req.count,
        "points": {"spread": SPREAD_POINTS, "metrics": METRIC_POINTS, "normalisation": "per-shape bounding box into [-1, 1]^3"},
        "heldout": {"path": str(req.heldout), "people": list(heldout.names), "shapes": n_h, "spread_x1e3": h_spread},
        "samples": rows["samples"],
        "train": rows.get("train"),
        "contact_sheet": SHEET_NAME if sheet is not None else None,
        "seconds": timings,
    }
    with atomic_output(req.out / RESULT_NAME) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
    return doc


def result_table(doc: dict):
    """The rich table of a generation.json document: samples, the training set (reference) and the held-out set."""
    from rich.table import Table

    caption = ("training: the people trained on against the same held-out people (the real-vs-real reference)"
               if doc["train"] is not None else "no --train-data: the real-vs-real reference row is omitted")
    table = Table(title=f"gdna eval generation: {doc['model']}, prior {doc['prior']}, {doc['count']} samples at "
                  f"resolution {doc['resolution']} vs {doc['heldout']['shapes']} held-out people",
                  title_justify="left", caption=caption, caption_justify="left")
    for col in ("set", "shapes", "spread", "spread ratio", "MMD-CD x1e3", "COV-CD %", "1-NNA-CD %"):
        table.add_column(col, justify="left" if col == "set" else "right")

    def row(name: str, r: dict) -> None:
        table.add_row(name, str(r["shapes"]), f"{r['spread_x1e3']:.2f}", f"{r['spread_ratio']:.2f}",
                      f"{r['mmd_cd_x1e3']:.2f}", f"{r['cov_cd_percent']:.1f}", f"{r['one_nna_cd_percent']:.1f}")

    row("samples", doc["samples"])
    if doc["train"] is not None:
        row("training", doc["train"])
    h = doc["heldout"]
    table.add_row("held-out", str(h["shapes"]), f"{h['spread_x1e3']:.2f}", "1.00", "-", "-", "-")
    return table
