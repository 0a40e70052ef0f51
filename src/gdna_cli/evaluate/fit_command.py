"""The work behind ``gdna eval fit``: every scan of a dataset folder fitted, the full fit against the body alone.

Each scan of ``DATA/scans`` (the synth layout; the params next to the scans are never read) is fitted
as ``gdna fit`` fits it (:func:`gdna_cli.fit.full.fit_folder`); its registration is the ``--body-only``
result, measured the same way against the same scan samples. The mean and median of each metric go
side by side for the two, with the seconds per scan. With ``--out`` the per-scan outputs go to
``DIR/<id>/`` (a re-run keeps the scans already fitted) and the summary to ``DIR/fit_eval.json``.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np

from gdna_cli.errors import GdnaError

RESULT_NAME = "fit_eval.json"
EVAL_FORMAT_VERSION = 1
# The metrics summarised (metrics.json "fit" / "body_only" keys), their labels and display factors.
METRICS = (("scan_to_fit_mean_m", "scan-to-fit mean (mm)", 1000.0), ("fit_to_scan_mean_m", "fit-to-scan mean (mm)", 1000.0),
           ("chamfer_m", "Chamfer (mm)", 1000.0), ("scan_to_fit_mean_units", "scan-to-fit mean (scan units)", 1.0),
           ("fit_to_scan_mean_units", "fit-to-scan mean (scan units)", 1.0),
           ("normal_consistency", "normal consistency", 1.0), ("fscore", "F-score at 1 cm", 1.0))


@dataclasses.dataclass
class FitEvalRequest:
    data: Path
    out: Path | None = None
    model: Path | None = None  # None: the shipped default model
    limit: int | None = None
    device: str | None = None
    overlay: bool = True


def summarise(per_scan: dict[str, dict]) -> dict:
    """{"fit": {key: {"mean", "median"}}, "body_only": {...}, ("fit_other_surface": {...},) "seconds": {stage: {"mean",
    "median", "max"}}, "cpu_seconds": {...}} over the metrics.json documents of the scans (id -> document)."""
    docs = list(per_scan.values())
    out: dict = {}
    # the fit's other posed surface (metrics.json "fit_other_surface", LatentFitConfig.fitted_surface) when every
    # scan has it (fits written before it do not)
    other = ("fit_other_surface",) if all(d.get("fit_other_surface") for d in docs) else ()
    for side in ("fit", "body_only", *other):
        out[side] = {}
        for key, _, _ in METRICS:
            values = np.array([d[side][key] for d in docs], np.float64)
            out[side][key] = {"mean": round(float(values.mean()), 6), "median": round(float(np.median(values)), 6)}
    for clock in ("seconds", "cpu_seconds"):
        stages = sorted({k for d in docs for k in d.get(clock, {})})
        if not stages:
            continue
        out[clock] = {}
        for stage in stages:
            values = np.array([d[clock][stage] for d in docs if stage in d.get(clock, {})], np.float64)
            out[clock][stage] = {"mean": round(float(values.mean()), 2), "median": round(float(np.median(values)), 2),
                                 "max": round(float(values.max()), 2)}
    return out


def run_fit_eval(req: FitEvalRequest, show_progress: bool = True) -> dict:
    """Fit every scan of ``req.data`` and summarise; writes ``out/fit_eval.json`` when ``req.out`` is given."""
    from gdna_cli.api import load_model
    from gdna_cli.fit.command import check_output_dir
    from gdna_cli.fit.full import fit_folder

    data = Path(req.data)
    if not data.is_dir():
        raise GdnaError(f"{data}: no such dataset folder")
    if not (data / "scans").is_dir():
        raise GdnaError(f"{data}: no scans/ folder (the dataset layout gdna synth writes)")
    if req.limit is not None and req.limit < 1:
        raise GdnaError(f"--limit {req.limit}: must be at least 1")
    if req.out is not None:
        check_output_dir(Path(req.out))
    model = load_model(req.model, req.device)
    with tempfile.TemporaryDirectory(prefix="gdna-eval-fit-") as scratch:
        out = Path(req.out) if req.out is not None else Path(scratch)
        counts = fit_folder(data, out, model.modelfile, model.model_id, overlay=req.overlay and req.out is not None,
                            show_progress=show_progress, limit=req.limit)
    per_scan = counts["metrics"]
    if not per_scan:
        raise GdnaError(f"{data}: no scan could be fitted ({counts['skipped']} skipped)")
    doc = {
        "format_version": EVAL_FORMAT_VERSION,
        "data": str(data),
        "model": model.model_id,
        "scans": len(per_scan),
        "skipped": counts["skipped"],
        "poor_fits": sorted(k for k, d in per_scan.items() if d["poor_fit"]),
        # poor fits from a training code fitted again from the prior mean (LatentFitConfig.retry_poor_from_mean)
        "fitted_again": {k: _retry(d)["kept"] for k, d in sorted(per_scan.items()) if _retry(d)},
        "summary": summarise(per_scan),
        "per_scan": {k: {"fit": d["fit"], "body_only": d["body_only"], "seconds": d["seconds"],
                         "cpu_seconds": d.get("cpu_seconds", {}), "poor_fit": d["poor_fit"],
                         "poor_fit_reasons": d["poor_fit_reasons"], "start": d.get("latent", {}).get("start")}
                     for k, d in sorted(per_scan.items())},
    }
    if req.out is not None:
        from gdna_cli.fileio import atomic_output

        with atomic_output(Path(req.out) / RESULT_NAME) as tmp:
            tmp.write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def _retry(metrics: dict) -> dict | None:
    """A fit's second attempt from the prior mean (metrics.json latent.retry), None when there was none."""
    return (metrics.get("latent") or {}).get("retry")


def result_table(doc: dict):
    """A rich table: each metric's mean and median for the full fit and the body alone."""
    from rich.table import Table

    s = doc["summary"]
    table = Table(title=f"gdna eval fit: {doc['scans']} scans of {doc['data']} ({doc['model']})", title_justify="left")
    for col in ("metric", "full fit mean", "full fit median", "body only mean", "body only median"):
        table.add_column(col, justify="left" if col == "metric" else "right")
    for key, label, factor in METRICS:
        f, b = s["fit"][key], s["body_only"][key]
        fmt = "{:.1f}" if factor > 1 else "{:.3f}"
        table.add_row(label, *(fmt.format(v * factor) for v in (f["mean"], f["median"], b["mean"], b["median"])))
    total = s["seconds"].get("total")
    if total is not None:
        table.add_row("seconds per scan (both)", f"{total['mean']:.1f}", f"{total['median']:.1f}", "", "")
    cpu = s.get("cpu_seconds", {}).get("total")
    if cpu is not None:
        table.add_row("CPU seconds per scan (both)", f"{cpu['mean']:.1f}", f"{cpu['median']:.1f}", "", "")
    reg = s["seconds"].get("register")
    if reg is not None:
        table.add_row("seconds of the registration", "", "", f"{reg['mean']:.1f}", f"{reg['median']:.1f}")
    table.caption = (f"poor fits: {', '.join(doc['poor_fits'])}" if doc["poor_fits"] else "no poor fits")
    o = s.get("fit_other_surface")
    if o is not None:
        table.caption += (f"; the fit's other surface (not fitted.ply): scan-to-fit {o['scan_to_fit_mean_m']['mean'] * 1000:.1f}"
                          f" mm, fit-to-scan {o['fit_to_scan_mean_m']['mean'] * 1000:.1f} mm (means)")
    again = doc.get("fitted_again") or {}
    if again:
        kept = sum(v == "again" for v in again.values())
        table.caption += f"; fitted again from the prior mean: {len(again)} (the second fit kept for {kept})"
    return table
