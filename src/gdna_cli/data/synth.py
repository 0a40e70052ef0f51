"""``gdna synth``: clothed, posed, watertight synthetic scans with their body parameters and GT.

Per subject (all randomness from ``np.random.default_rng([seed, subject])``, so any number of
workers gives the same bytes):
1. a random adult Anny body (both genders, 1.5-2.0 m, a spread of weight and muscle);
2. in the canonical pose, an outfit of offset garments and free volumes (``garments.py``),
   meshed by MISE on the implicit clothed surface at ``voxel`` resolution, largest component;
3. skinning weights carried from the body (closest point, then Laplacian smoothing);
4. K poses: library frames (mocap and cycles) with random perturbation, posed by LBS.

Output (the dataset-folder contract, docs/formats.md): ``scans/<id>.ply`` + ``scans/<id>.npz``,
``gt/<id>.npz`` (evaluation only) and ``dataset.json``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import torch

from gdna_cli.data.garments import LABEL, LABELS, BodyFrame, Query
from gdna_cli.data.outfits import Outfit, OutfitConfig
from gdna_cli.errors import GdnaError
from gdna_cli.fileio import atomic_output, ensure_output_dir
from gdna_cli.formats.meshes import write_mesh
from gdna_cli.formats.params import ScanParams, write_npz_deterministic, write_params
from gdna_cli.geometry import barycentric, signed_distance, top_k_weights
from gdna_cli.model.mise import extract_isosurface, largest_component
from gdna_cli.progress import advance, progress_bar

# 2: the garment families of issue 17 (dresses, coats, hoodies, wide trousers, tank tops,
# ponytails, hats) and rest-pose skirt shells; a seed draws other outfits than under 1.
GENERATOR_VERSION = "gdna-synth-2"
DATASET_FORMAT_VERSION = 1
PROGRESS_DIR = ".synth"
GT_TOP_K = 4  # GT skinning weights stored as the top-k bones per vertex, renormalised
# An upper bound of any garment offset (m): the thickest jacket with folds stays below 6 cm, wide
# trousers at the hem below 8 cm (tests/test_outfits.py checks it over many draws).
MAX_GARMENT_OFFSET = 0.08
# Offsets are evaluated from this depth inside the body (m); deeper points are inside anyway.
OFFSET_BAND_INSIDE = 0.01
# ... up to this far beyond MAX_GARMENT_OFFSET outside (m): more than MISE's coarsest band (41 mm).
OFFSET_BAND_OUTSIDE = 0.05
# GT files are deflated at this zlib level: 1 is several times faster than the default 6 and
# the files stay ordinary .npz (about 10% larger).
GT_COMPRESS_LEVEL = 1


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """Every knob of the generator, with where its value comes from."""

    voxel: float = 0.004  # finest meshing step (m): the issue asks for about 4 mm or finer
    mise_steps: int = 3  # coarse grid = voxel * 2^steps (32 mm); thinner parts are caught by the distance band
    distance_band: float = 0.75  # MISE distance band in cell diagonals: L / 2 for the field's Lipschitz bound L = 1.5
    box_margin: float = 0.12  # m around the canonical body: room for jackets, skirts and hair
    far_grid_spacing: float = 0.05  # m, FarBound's grid: ~20k exact queries buy a bound for every far point
    weight_smoothing_iters: int = 8  # Laplacian smoothing of carried weights (synth-notes: "a few steps")
    loose_smoothing_iters: int = 60  # extra smoothing on loose volumes (hair, hood; shells only at their junction)
    shell_junction_rings: int = 6  # shell weights are smoothed this many edges (~2.4 cm) from the rest of the mesh
    smoothing_rate: float = 0.5
    age_range: tuple[float, float] = (0.62, 0.95)  # Anny age: 0.667 = "young" adult anchor, 1.0 = "old"
    height_range: tuple[float, float] = (1.5, 2.0)  # metres, rest pose
    muscle_range: tuple[float, float] = (0.1, 0.9)
    weight_range: tuple[float, float] = (0.1, 0.9)
    proportions_range: tuple[float, float] = (0.2, 0.8)
    pose_noise: float = 0.08  # rad, Gaussian per non-root bone and axis
    yaw_range_deg: float = 30.0  # random turn about the up axis
    pose_sources: tuple[tuple[str, float], ...] = (
        ("cmu-01-01", 0.25), ("cmu-01-03", 0.25), ("walk", 0.15), ("run", 0.1), ("jump", 0.05),
        ("sit", 0.04), ("crouch", 0.04), ("arms-up", 0.04), ("t-pose", 0.04), ("a-pose", 0.04),
    )
    split_fractions: tuple[float, float] = (0.1, 0.1)  # val, test (by subject)
    outfit: OutfitConfig = dataclasses.field(default_factory=OutfitConfig)


def scan_id(subject: int, k: int) -> str:
    return f"s{subject:04d}_p{k:02d}"


# --------------------------------------------------------------------------------------
# One subject
# --------------------------------------------------------------------------------------


def draw_betas(rng: np.random.Generator, body, config: SynthConfig, max_tries: int = 50) -> np.ndarray:
    """Random adult betas whose rest height lies in the configured range."""
    for _ in range(max_tries):
        b = np.array([
            rng.uniform(0, 1), rng.uniform(*config.age_range), rng.uniform(*config.muscle_range),
            rng.uniform(*config.weight_range), rng.uniform(0, 1), rng.uniform(*config.proportions_range),
        ], np.float32)
        with torch.no_grad():
            z = body.rest(torch.from_numpy(b)[None]).vertices[0, :, 2]
        if config.height_range[0] <= float(z.max() - z.min()) <= config.height_range[1]:
            return b
    raise RuntimeError("could not draw a body within the height range")


@dataclasses.dataclass
class CanonicalSubject:
    betas: np.ndarray
    frame: BodyFrame
    outfit: Outfit
    vertices: np.ndarray  # clothed canonical mesh (V, 3)
    faces: np.ndarray
    weights: np.ndarray  # (V, J)
    labels: np.ndarray  # (V,) garment label per vertex
    canonical_transforms: np.ndarray  # (J, 4, 4) rest -> canonical
    rest_joints: np.ndarray
    rest_vertices: np.ndarray
    queries: int


def closest_body_points(frame: BodyFrame, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Body signed distance (N,), closest face (N,), closest point (N, 3) and its barycentrics (N, 3)."""
    s_body, face, closest = signed_distance(frame.vertices, frame.faces, x)
    tri = frame.faces[face]
    bary = barycentric(closest, frame.vertices[tri[:, 0]], frame.vertices[tri[:, 1]], frame.vertices[tri[:, 2]])
    return s_body, face, closest, bary


@dataclasses.dataclass
class FarBound:
    """A cheap lower bound of the body's signed distance, from exact values on a coarse grid.

    The signed distance is 1-Lipschitz, so s(x) >= s(g) - |x - g| for the nearest grid node g.
    Where the bound settles the clothed field's value, no exact body query is needed there (see
    clothed_field); loose shells put much of their surface far from the body.
    """

    origin: np.ndarray  # (3,)
    spacing: float
    values: np.ndarray  # (nx, ny, nz) exact body signed distances at the nodes

    @staticmethod
    def build(frame: BodyFrame, lo: np.ndarray, hi: np.ndarray, spacing: float) -> FarBound:
        counts = np.ceil((hi - lo) / spacing).astype(np.int64) + 1
        axes = [lo[i] + spacing * np.arange(counts[i]) for i in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        values = signed_distance(frame.vertices, frame.faces, nodes)[0].reshape(*counts)
        return FarBound(np.asarray(lo, np.float64), float(spacing), values)

    def lower(self, x: np.ndarray) -> np.ndarray:
        """A lower bound (N,) of the body's signed distance at points x (N, 3)."""
        idx = np.clip(np.rint((x - self.origin) / self.spacing).astype(np.int64), 0, np.array(self.values.shape) - 1)
        node = self.origin + idx * self.spacing
        return self.values[idx[:, 0], idx[:, 1], idx[:, 2]] - np.linalg.norm(x - node, axis=1)


def clothed_field(frame: BodyFrame, outfit: Outfit, max_offset: float = MAX_GARMENT_OFFSET, far: FarBound | None = None):
    """The clothed implicit as a MISE field: points (N, 3) -> values (N,), positive inside.

    far: skip the exact body query (and the garment offsets) where its bound settles the value:
    * where a free volume is closer than the bound minus max_offset, the volume is the surface
      there and the value is the volume's, exactly as the full computation gives it;
    * beyond max_offset + OFFSET_BAND_OUTSIDE the value is bound - max_offset >= OFFSET_BAND_OUTSIDE instead of
      s_body - max_offset: both lie outside MISE's largest band, so the same cells split, and a
      cell that holds the surface there holds a volume's, whose value is exact: the mesh is the same.
    """

    def field(x: np.ndarray) -> np.ndarray:
        vol = np.full(len(x), np.inf)
        for v in outfit.volumes:
            vol = np.minimum(vol, v.signed_distance(x))
        s = np.empty(len(x))
        if far is not None:
            bound = far.lower(x) - max_offset  # <= the offset surface's value
            settled = (bound > OFFSET_BAND_OUTSIDE) | (vol < bound)
            s[settled] = bound[settled]
            exact = np.flatnonzero(~settled)
        else:
            exact = np.arange(len(x))
        s_body, face, closest, bary = closest_body_points(frame, x[exact])
        # Garments only move the surface within [0, max_offset] outside the body. Deeper inside
        # the body, the offset does not matter; far outside, s_body - max_offset is a lower bound
        # of the true value that stays above MISE's coarsest band, so no cell is wrongly skipped.
        s_exact = np.where(s_body > 0, s_body - max_offset, s_body)
        near = np.flatnonzero((s_body > -OFFSET_BAND_INSIDE) & (s_body < max_offset + OFFSET_BAND_OUTSIDE))
        o, _ = outfit.offset(frame, Query.at(frame, closest[near], face[near], bary[near]))
        s_exact[near] = s_body[near] - o
        s[exact] = s_exact
        return -np.minimum(s, vol)

    return field


def vertex_attributes(frame: BodyFrame, outfit: Outfit, weights: np.ndarray, verts: np.ndarray,
                      far: FarBound | None = None,
                      max_offset: float = MAX_GARMENT_OFFSET) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Carried skinning weights (V, J), garment labels (V,) and owners (V,) at clothed vertices.

    owner: the index in outfit.volumes of the free volume the vertex lies on, -1 for the offset surface.
    Where ``far`` shows a volume is closer than the offset surface can be, that volume owns the
    vertex; when it also skins itself without carried weights, the body query is skipped (the
    carried weights stay 0 there).
    """
    n = len(verts)
    vol_s = [vol.signed_distance(verts) for vol in outfit.volumes]
    skip = np.zeros(n, bool)
    if far is not None and vol_s:
        stack = np.stack(vol_s, 1)
        first_min = stack.argmin(1)  # the owner in the sequence below whenever the minimum beats the offset
        settled = stack[np.arange(n), first_min] < far.lower(verts) - max_offset
        self_skinned = np.array([bool(getattr(vol, "skin_ignores_carried", False)) for vol in outfit.volumes])
        skip = settled & self_skinned[first_min]
    exact = np.flatnonzero(~skip)
    w = np.zeros((n, weights.shape[1]))
    labels = np.full(n, LABEL["skin"])
    s_offset = np.full(n, np.inf)
    s_body, face, closest, bary = closest_body_points(frame, verts[exact])
    w[exact] = (weights[frame.faces[face]] * bary[..., None]).sum(1)
    o, labels[exact] = outfit.offset(frame, Query.at(frame, closest, face, bary))
    s_offset[exact] = s_body - o
    owner = np.full(n, -1)
    for i, (vol, s_vol) in enumerate(zip(outfit.volumes, vol_s)):
        wins = s_vol < s_offset
        labels = np.where(wins, LABEL[vol.label], labels)
        owner[wins] = i
        s_offset = np.minimum(s_offset, s_vol)
    return w, labels, owner


def volume_weights(weights: np.ndarray, verts: np.ndarray, owner: np.ndarray, outfit: Outfit, bone_names) -> np.ndarray:
    """Weights of vertices on free volumes that skin themselves (``skin``: loose shells, hood, peak).

    The closest body point would tie each side of a skirt to one leg and tear it between the legs
    when posed; shells blend pelvis and legs instead (``shells.LegBlend``).
    """
    out = weights.copy()
    for i, vol in enumerate(outfit.volumes):
        on = owner == i
        if on.any() and hasattr(vol, "skin"):
            out[on] = vol.skin(verts[on], weights[on], bone_names)
    return out


def neighbour_average(faces: np.ndarray, n: int):
    """The (n, n) float32 CSR operator that averages each vertex's mesh neighbours."""
    import scipy.sparse as sp

    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2], faces[:, 1], faces[:, 2], faces[:, 0]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0], faces[:, 0], faces[:, 1], faces[:, 2]])
    adj = sp.csr_matrix((np.ones(len(rows), np.float32), (rows, cols)), shape=(n, n))
    adj.data[:] = 1.0
    deg = np.asarray(adj.sum(1)).ravel()
    return (sp.diags((1.0 / np.maximum(deg, 1)).astype(np.float32)) @ adj).tocsr()


def within_rings(seed: np.ndarray, average, rings: int) -> np.ndarray:
    """Vertices (V,) bool within ``rings`` mesh edges of a seed vertex; average: neighbour_average's operator."""
    reach = seed.astype(np.float32)
    for _ in range(rings):
        reach = np.maximum(reach, (average @ reach > 0).astype(np.float32))
    return reach > 0


def smooth_weights(weights: np.ndarray, faces: np.ndarray, iters: int, rate: float, mask: np.ndarray | None = None,
                   average=None) -> np.ndarray:
    """Uniform Laplacian smoothing of per-vertex weights over the mesh (only at mask vertices if given).

    average: ``neighbour_average(faces, V)`` if already built. Only the bones that are nonzero on
    the smoothed vertices or their neighbours are touched: the others stay 0 there, exactly.
    """
    n = len(weights)
    avg = neighbour_average(faces, n) if average is None else average
    w = weights.astype(np.float32)
    if mask is None:
        cols = np.flatnonzero(w.any(0))
        sub = np.ascontiguousarray(w[:, cols])
        for _ in range(iters):
            sub += rate * (avg @ sub - sub)
    else:
        sel = np.flatnonzero(mask)
        avg_sel = avg[sel]
        reach = np.union1d(sel, avg_sel.indices)  # the smoothed vertices and their neighbours
        cols = np.flatnonzero(w[reach].any(0))
        sub = np.ascontiguousarray(w[:, cols])
        x = sub[sel]
        for _ in range(iters):
            x += rate * (avg_sel @ sub - x)
            sub[sel] = x
    w[:, cols] = sub
    w = np.clip(w, 0.0, None)
    return w / w.sum(1, keepdims=True)


def canonical_frame(body, betas: np.ndarray):
    """The canonical body of betas (6,) as a BodyFrame, with its rest body and rest -> canonical transforms."""
    with torch.no_grad():
        rest = body.rest(torch.from_numpy(betas)[None])
        a_c = body.canonical_transforms(rest.joints)
        canon = body.posed_vertices(torch.from_numpy(betas)[None], body.canonical_rotvec()[None])[0].double().numpy()
        joints = body.posed_joints(rest.joints, a_c)[0].double().numpy()
        tails = body.posed_joints(rest.tails, a_c)[0].double().numpy()
    weights = body.skinning_weights.double().numpy()
    to_rest = np.linalg.inv(a_c[0].double().numpy())
    frame = BodyFrame.from_arrays(canon, body.faces.numpy(), weights, body.bone_names, joints, tails, to_rest)
    return frame, rest, a_c


def build_canonical(subject: int, seed: int, body, config: SynthConfig) -> CanonicalSubject:
    rng = np.random.default_rng([seed, subject])
    betas = draw_betas(rng, body, config)
    frame, rest, a_c = canonical_frame(body, betas)
    canon, weights = frame.vertices, frame.weights
    outfit = Outfit.draw(rng, frame, config.outfit)
    base = config.voxel * 2**config.mise_steps
    lo, hi = canon.min(0) - config.box_margin, canon.max(0) + config.box_margin
    far = FarBound.build(frame, lo, hi, config.far_grid_spacing)
    verts, faces, _, stats = extract_isosurface(
        clothed_field(frame, outfit, far=far), lo, hi,
        base_spacing=base, steps=config.mise_steps, level=0.0, distance_band=config.distance_band,
        band_levels=config.mise_steps - 1,  # the thinnest part (the skirt shell, >= 10 mm) spans two final steps
    )
    verts, faces = largest_component(verts, faces)
    w, labels, owner = vertex_attributes(frame, outfit, weights, verts, far=far)
    w = volume_weights(w, verts, owner, outfit, body.bone_names)
    average = neighbour_average(faces, len(verts))
    # Shell weights are a smooth analytic field already; uniform Laplacian smoothing would drift
    # them on the irregular mesh, and the shells' canonical-to-rest squeeze turns that drift into
    # folds. So they are smoothed only near where they meet the rest of the mesh.
    analytic = np.isin(owner, [i for i, vol in enumerate(outfit.volumes) if getattr(vol, "analytic_skin", False)])
    frozen = analytic & ~within_rings(~analytic, average, config.shell_junction_rings)
    w = smooth_weights(w, faces, config.weight_smoothing_iters, config.smoothing_rate, average=average,
                       mask=~frozen if frozen.any() else None)
    loose_volumes = [i for i, vol in enumerate(outfit.volumes) if vol.loose]
    loose = np.isin(owner, loose_volumes) & ~frozen
    if loose.any():
        w = smooth_weights(w, faces, config.loose_smoothing_iters, config.smoothing_rate, mask=loose, average=average)
    return CanonicalSubject(
        betas=betas, frame=frame, outfit=outfit, vertices=verts, faces=faces, weights=w.astype(np.float32),
        labels=labels.astype(np.uint8), canonical_transforms=a_c[0].numpy(), rest_joints=rest.joints[0].numpy(),
        rest_vertices=rest.vertices[0].numpy(), queries=stats.queries,
    )


def draw_pose(rng: np.random.Generator, config: SynthConfig, library: dict) -> tuple[np.ndarray, np.ndarray, str]:
    names = [n for n, _ in config.pose_sources]
    probs = np.array([p for _, p in config.pose_sources])
    name = names[rng.choice(len(names), p=probs / probs.sum())]
    seq = library[name]
    t = int(rng.integers(seq.num_frames))
    rotvec = seq.rotvec[t].astype(np.float64).copy()
    rotvec[1:] += rng.normal(0.0, config.pose_noise, rotvec[1:].shape)
    from gdna_cli.rotations import matrix_to_rotvec, rotvec_to_matrix

    yaw = np.deg2rad(rng.uniform(-config.yaw_range_deg, config.yaw_range_deg))
    root = rotvec_to_matrix(torch.tensor([0.0, 0.0, yaw], dtype=torch.float64)) @ rotvec_to_matrix(torch.from_numpy(rotvec[0]))
    rotvec[0] = matrix_to_rotvec(root).numpy()
    transl = np.array([0.0, 0.0, float(seq.transl[t, 2])])
    return rotvec.astype(np.float32), transl.astype(np.float32), f"{name}[{t}]"


def pose_subject(subj: CanonicalSubject, body, rotvec: np.ndarray, transl: np.ndarray):
    """Posed clothed vertices (V, 3), posed naked body (Vb, 3) and the grounded translation."""
    from gdna_cli.body import linear_blend_skinning

    with torch.no_grad():
        joints = torch.from_numpy(subj.rest_joints)[None]
        a_t = body.bone_transforms(joints, torch.from_numpy(rotvec)[None], torch.from_numpy(transl)[None])
        rel = a_t[0] @ torch.linalg.inv(torch.from_numpy(subj.canonical_transforms))
        posed = linear_blend_skinning(torch.from_numpy(subj.vertices).float()[None], torch.from_numpy(subj.weights), rel[None])[0]
        lift = -float(posed[:, 2].min())  # the scan stands on z = 0
        transl = transl + np.array([0.0, 0.0, lift], np.float32)
        posed[:, 2] += lift
        naked = body.posed_vertices(torch.from_numpy(subj.betas)[None], torch.from_numpy(rotvec)[None],
                                    torch.from_numpy(transl)[None])[0]
    return posed.numpy(), naked.numpy(), transl


def subject_done(out: Path, subject: int, k: int) -> bool:
    return all(
        (out / "scans" / f"{scan_id(subject, i)}.{ext}").exists() and (out / "gt" / f"{scan_id(subject, i)}.npz").exists()
        for i in range(k) for ext in ("ply", "npz")
    )


def make_subject(subject: int, seed: int, k: int, out: Path, config: SynthConfig) -> dict:
    """Build and write one subject's K scans; returns its summary for dataset.json."""
    from gdna_cli.body import RIG, load_body_model
    from gdna_cli.formats.poses import load_library_pose

    start = time.perf_counter()
    body = load_body_model()
    subj = build_canonical(subject, seed, body, config)
    library = {name: load_library_pose(name, bone_names=body.bone_names) for name, _ in config.pose_sources}
    rng = np.random.default_rng([seed, subject, 1])
    idx, w = top_k_weights(subj.weights, GT_TOP_K)
    idx, w = idx.astype(np.uint8), w.astype(np.float32)
    poses = []
    for i in range(k):
        rotvec, transl, source = draw_pose(rng, config, library)
        posed, naked, transl = pose_subject(subj, body, rotvec, transl)
        sid = scan_id(subject, i)
        write_npz_deterministic(out / "gt" / f"{sid}.npz", dict(
            canonical_vertices=subj.vertices.astype(np.float32), faces=subj.faces.astype(np.int32),
            weight_index=idx, weight_value=w, labels=subj.labels, label_names=np.array(LABELS),
            posed_body_vertices=naked.astype(np.float32), body_faces=body.faces.numpy().astype(np.int32),
        ), compress=True, compresslevel=GT_COMPRESS_LEVEL)
        write_params(out / "scans" / f"{sid}.npz", ScanParams(RIG, subj.betas, rotvec, transl))
        write_mesh(out / "scans" / f"{sid}.ply", posed, subj.faces)
        poses.append(source)
    return {
        "subject": subject, "betas": [round(float(b), 6) for b in subj.betas], "outfit": subj.outfit.description,
        "poses": poses, "vertices": int(len(subj.vertices)), "seconds": time.perf_counter() - start,
    }


# --------------------------------------------------------------------------------------
# The dataset
# --------------------------------------------------------------------------------------


def assign_splits(num_subjects: int, seed: int, fractions: tuple[float, float]) -> dict[int, str]:
    order = np.random.default_rng([seed, 2**31 - 1]).permutation(num_subjects)
    # At least one subject for a split of a positive fraction (from 3 subjects on), none for a split of fraction 0.
    n_val, n_test = (max(int(round(f * num_subjects)), 1) if f > 0 and num_subjects >= 3 else 0 for f in fractions)
    split = {}
    for rank, s in enumerate(order):
        split[int(s)] = "test" if rank < n_test else "val" if rank < n_test + n_val else "train"
    return split


def write_dataset_json(out: Path, num_subjects: int, k: int, seed: int, config: SynthConfig, summaries: dict[int, dict]) -> Path:
    split = assign_splits(num_subjects, seed, config.split_fractions)
    ids = [scan_id(s, i) for s in range(num_subjects) for i in range(k)]
    doc = {
        "format_version": DATASET_FORMAT_VERSION,
        "generator": GENERATOR_VERSION,
        "seed": seed,
        "subjects_count": num_subjects,
        "poses_per_subject": k,
        "ids": ids,
        "subjects": {sid: f"s{int(sid[1:5]):04d}" for sid in ids},
        "splits": {name: [sid for sid in ids if split[int(sid[1:5])] == name] for name in ("train", "val", "test")},
        "subject_info": {
            f"s{s:04d}": {key: summaries[s][key] for key in ("betas", "outfit", "poses", "vertices")} for s in sorted(summaries)
        },
        "config": json.loads(json.dumps(dataclasses.asdict(config))),
    }
    path = out / "dataset.json"
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return path


def _summary_path(out: Path, subject: int) -> Path:
    """Per-subject summaries, kept so that a resumed run can write the full dataset.json."""
    return out / PROGRESS_DIR / f"s{subject:04d}.json"


def _run_subject(args) -> dict:
    subject, seed, k, out, config = args
    # One torch thread everywhere: float results then do not depend on the worker count.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        summary = make_subject(subject, seed, k, out, config)
    finally:
        torch.set_num_threads(threads)
    timing = summary.pop("seconds")
    with atomic_output(_summary_path(out, subject)) as tmp:
        tmp.write_text(json.dumps(summary, sort_keys=True) + "\n")
    summary["seconds"] = timing
    return summary


def synthesize(out: Path, subjects: int, poses_per_subject: int, seed: int = 0, workers: int = 1,
               config: SynthConfig | None = None, progress: bool = True) -> dict:
    """Generate (or resume) a synthetic dataset. Returns {"done": n, "skipped": n, "seconds_per_subject": x}."""
    config = config or SynthConfig()
    if subjects < 1 or poses_per_subject < 1:
        raise GdnaError("--subjects and --poses-per-subject must be at least 1")
    if workers < 1:
        raise GdnaError("--workers must be at least 1")
    out = ensure_output_dir(out)
    existing = out / "dataset.json"
    if existing.exists():
        try:
            prev = json.loads(existing.read_text())
        except (OSError, ValueError):
            raise GdnaError(f"{existing}: exists but is not a readable dataset.json; choose another --out") from None
        if (prev.get("seed") != seed or prev.get("generator") != GENERATOR_VERSION
                or prev.get("poses_per_subject") != poses_per_subject):
            raise GdnaError(f"{out}: holds a dataset made with other settings (seed, poses per subject or generator); "
                            "choose another --out")
        # datasets made before solid_loose existed hold hollow shells
        made_solid = prev.get("config", {}).get("outfit", {}).get("solid_loose", False)
        if made_solid != config.outfit.solid_loose:
            raise GdnaError(f"{out}: holds a dataset made with {'--solid-loose' if made_solid else '--hollow-loose'} "
                            "(filled or hollow skirts); choose another --out or pass that flag")
    for sub in ("scans", "gt", PROGRESS_DIR):
        ensure_output_dir(out / sub)
    from gdna_cli.body import load_body_model

    load_body_model()  # build Anny's cache once, before any worker starts
    todo = [s for s in range(subjects) if not (subject_done(out, s, poses_per_subject) and _summary_path(out, s).exists())]
    summaries: dict[int, dict] = {}
    for s in range(subjects):
        if s not in todo:
            summaries[s] = json.loads(_summary_path(out, s).read_text())
    start = time.perf_counter()
    jobs = [(s, seed, poses_per_subject, out, config) for s in todo]
    with progress_bar(progress, transient=False) as bar:
        task = bar.add_task("synth", total=len(jobs)) if bar is not None else None
        if workers == 1 or len(jobs) <= 1:
            results = map(_run_subject, jobs)
        else:
            import multiprocessing as mp

            pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"))
            results = (f.result() for f in as_completed([pool.submit(_run_subject, job) for job in jobs]))
        try:
            for res in results:
                summaries[res["subject"]] = res
                advance(bar, task)
        finally:
            if workers > 1 and len(jobs) > 1:
                pool.shutdown(wait=True, cancel_futures=True)
    elapsed = time.perf_counter() - start
    for s in summaries.values():
        s.pop("seconds", None)
    write_dataset_json(out, subjects, poses_per_subject, seed, config, summaries)
    return {"done": len(todo), "skipped": subjects - len(todo), "seconds": elapsed,
            "seconds_per_subject": elapsed / max(len(todo), 1)}
