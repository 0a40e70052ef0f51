"""Body registration: Anny's betas, local rotations, a global rotation and translation (and a
free scale when no unit fits) optimised against a scan, many starts batched, coarse to fine.

Frames:
- *scan frame*: the file's coordinates and units;
- *working frame*: ``x_w = s (x - c)``: metres (s metres per scan unit), centred on the scan;
  the optimisation runs here;
- *normalised frame*: ``x_n = s P x``: metres, the chosen up axis as +Z and front as -Y
  (P a signed permutation); the output params live here (the dataset contract's frame).

The body of a hypothesis in the working frame is ``k R (b - h0) + t``: b the body posed by its
local rotations with the root at rest, h0 its rest root joint, R = R_h exp(delta) with R_h the
start orientation, k = 1 unless the scale is free.

Losses (per hypothesis, so hypotheses are ranked by them):
- body-to-scan: Geman-McClure of each body point's distance to the nearest scan sample (exact
  queries, or trilinear in the scan's distance grid for the coarse first stage), weighted by
  whether the point is outside the scan (winding-number grid) or inside: outside costs more, so
  loose clothing does not inflate the body;
- scan-to-body: Geman-McClure of each scan sample's distance to the nearest body point;
- tips (first stages): Geman-McClure of the distances (less a tolerance) between the scan's
  geodesic extremities and the body's tips (feet, hands, head), matched one to one
  (``gdna_cli.fit.extremities``);
- pose prior (squared rotations), soft joint limits, betas prior;
- torso clearance: elbows and wrists kept out of the torso (squared depth inside a capsule
  around the spine), so arms do not cross through the body.
Betas enter through a linearisation of Anny's rest vertices and joints, re-taken at the start
of every stage; the result is evaluated with the exact body model.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import itertools
import math

import numpy as np
import torch

from gdna_cli.body import BodyModel, forward_kinematics, linear_blend_skinning
from gdna_cli.fit.config import RegistrationConfig, StageConfig
from gdna_cli.fit.scan import (
    RawScan,
    ScanError,
    axis_vector,
    infer_units,
    inlier_mask,
    nearest_axis,
    principal_axes,
    robust_extent,
    surface_samples,
)
from gdna_cli.rotations import matrix_to_rotvec, rotvec_to_matrix


@dataclasses.dataclass
class Problem:
    """A scan ready to fit.

    points: (N, 3) working-frame inlier samples (metres); scale: metres per scan unit (start
    value when free); centre: (3,) scan-frame centre; hyp_rot: (H, 3, 3) start orientations
    (body frame -> working frame); hyp_pose: (H, J, 3) start local rotations; hyp_up: (H,) index
    of each start's up hypothesis (into up_hypotheses' list);
    grid: winding-number grid (1, 1, D, H, W) over [grid_lo, grid_hi] or None for point clouds;
    distance: distance from each node of the same lattice to the nearest sample (1, 1, D, H, W);
    tips: (E, 3) working-frame geodesic extremities of the samples (E <= config.tip_count).
    """

    points: torch.Tensor
    scale: float
    units: str
    centre: np.ndarray
    hyp_rot: torch.Tensor
    hyp_pose: torch.Tensor
    hyp_labels: list[str]
    hyp_up: torch.Tensor
    grid: torch.Tensor | None
    grid_lo: torch.Tensor
    grid_hi: torch.Tensor
    distance: torch.Tensor
    up_guess: str
    outliers: int
    tips: torch.Tensor


@dataclasses.dataclass
class Fit:
    """The registration result. betas: (6,); rotvec: (J, 3) local rotations (root zero);
    rot: (3, 3) body -> working frame; transl: (3,) = t - k R h0 in the working frame
    (body point b goes to k R b + transl); k: free-scale factor (1 unless units are free)."""

    betas: torch.Tensor
    rotvec: torch.Tensor
    rot: torch.Tensor
    transl: torch.Tensor
    k: float
    loss: float
    label: str
    stage_seconds: dict


# --------------------------------------------------------------------------------------
# Problem setup
# --------------------------------------------------------------------------------------


def prepare(scan: RawScan, body: BodyModel, config: RegistrationConfig, *, units: str = "auto", up: str = "auto",
            front: str = "auto", start_poses: dict[str, np.ndarray] | None = None) -> Problem:
    """Samples, outlier removal, units, centre, the winding-number and distance grids and the start hypotheses."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(config.seed)
    samples = surface_samples(scan, config.sample_points, rng)
    keep = inlier_mask(samples, config.outlier_neighbours, config.outlier_factor)
    inliers = samples[keep]
    if len(inliers) < config.min_points:
        raise ScanError(f"{scan.path}: fewer than {config.min_points} points left after removing stray points")
    up_dirs, up_names = up_hypotheses(inliers, up, config)
    height = robust_extent(inliers, up_dirs[0], config.extent_quantile)
    if units == "auto":
        unit_name, scale = infer_units(height, config)
    elif units == "free":
        unit_name, scale = "free", config.typical_height_m / height
    else:
        from gdna_cli.fit.config import UNITS

        if units not in UNITS:
            raise ScanError(f"--units {units!r}: choose auto, {', '.join(UNITS)} or free")
        unit_name, scale = units, UNITS[units]
    lo, hi = np.quantile(inliers, [config.extent_quantile, 1 - config.extent_quantile], axis=0)
    centre = (lo + hi) / 2
    work = (inliers - centre) * scale
    rots, labels = start_orientations(up_dirs, work, front, config.yaws_deg, up_names)
    poses = start_poses or {"a-pose": np.zeros((body.num_bones, 3), np.float32)}
    hyp_rot = torch.tensor(np.repeat(rots, len(poses), 0), dtype=torch.float32)
    hyp_pose = torch.tensor(np.stack([p for _ in rots for p in poses.values()]), dtype=torch.float32)
    hyp_labels = [f"{lab}, {name}" for lab in labels for name in poses]
    hyp_up = torch.arange(len(up_dirs)).repeat_interleave(len(rots) // len(up_dirs) * len(poses))
    query, shape, glo, ghi = grid_lattice(work, config)
    grid = None
    if scan.faces is not None:
        grid = lattice_values(winding_grid((scan.vertices - centre) * scale, scan.faces, query), shape)
    distance = lattice_values(cKDTree(work).query(query, k=1, workers=1)[0], shape)
    return Problem(points=torch.tensor(work, dtype=torch.float32), scale=float(scale), units=unit_name,
                   centre=centre, hyp_rot=hyp_rot, hyp_pose=hyp_pose, hyp_labels=hyp_labels,
                   hyp_up=hyp_up, grid=grid,
                   grid_lo=glo, grid_hi=ghi, distance=distance, up_guess=nearest_axis(up_dirs[0]),
                   outliers=int((~keep).sum()),
                   tips=torch.tensor(scan_tips(work, config), dtype=torch.float32))


def up_hypotheses(points: np.ndarray, up: str, config: RegistrationConfig) -> tuple[list[np.ndarray], list[str]]:
    """The up directions to try (unit (3,) each) and their names ("+pc1", ...) for samples (N, 3).

    Given --up, that axis alone. Otherwise both signs of the longest principal axis, and both
    signs of the second when its robust extent is at least config.second_up_ratio x the first's
    (a T-pose: the arm span is about the height, and which of the two is the longer principal
    axis is a matter of sleeves, hands and hair).
    """
    if up != "auto":
        return [axis_vector(up)], [up]
    axes = principal_axes(points)
    dirs, names = [axes[0], -axes[0]], ["+pc1", "-pc1"]
    first, second = (robust_extent(points, a, config.extent_quantile) for a in axes[:2])
    if second >= config.second_up_ratio * first:
        dirs += [axes[1], -axes[1]]
        names += ["+pc2", "-pc2"]
    return dirs, names


def scan_tips(points: np.ndarray, config: RegistrationConfig) -> np.ndarray:
    """(E, 3) geodesic extremities of working-frame samples (N, 3), farthest first."""
    from gdna_cli.fit.extremities import bridge_parts, geodesic_extremities, knn_graph

    graph = knn_graph(points, config.tip_neighbours, config.tip_max_edge)
    graph = bridge_parts(points, graph, config.tip_bridge_gap, max(1, int(config.tip_min_part * len(points))))
    index, _ = geodesic_extremities(points, graph, config.tip_count, config.tip_radius)
    return points[index]


_BODY_TIPS: dict = {}


def body_tips(body: BodyModel, config: RegistrationConfig) -> torch.Tensor:
    """(E,) vertex indices of the neutral rest body's geodesic extremities (feet, hands, head)."""
    key = (id(body), config.tip_count, config.tip_radius)
    if key not in _BODY_TIPS:
        from gdna_cli.fit.extremities import geodesic_extremities, mesh_graph

        rest = body.rest(body.neutral_betas()).vertices[0].numpy()
        faces = body.faces.numpy()
        index, _ = geodesic_extremities(rest, mesh_graph(rest, faces), config.tip_count, config.tip_radius)
        _BODY_TIPS[key] = torch.from_numpy(index)
    return _BODY_TIPS[key]


def start_orientations(up_dirs: list[np.ndarray], points: np.ndarray, front: str, yaws_deg,
                       up_names: list[str] | None = None) -> tuple[np.ndarray, list[str]]:
    """(H, 3, 3) body -> working rotations and labels: each up direction (named by up_names) x each facing.

    The facing starts along the thinnest horizontal principal direction of points (N, 3) and
    turns by every yaw (or is the --front axis).
    """
    rots, labels = [], []
    up_names = up_names or [f"{'+' if u[np.argmax(np.abs(u))] > 0 else '-'}pc1" for u in up_dirs]
    for up, up_name in zip(up_dirs, up_names):
        up = up / np.linalg.norm(up)
        if front != "auto":
            f = axis_vector(front)
            if abs(f @ up) > 1e-6:
                raise ScanError(f"--front {front} is not perpendicular to the up axis")
            fronts = [(f, front)]
        else:
            flat = points - np.outer(points @ up, up)
            axes = principal_axes(flat)
            base = axes[1] - (axes[1] @ up) * up  # the thinner horizontal spread: front-back
            base /= np.linalg.norm(base)
            fronts = [(rotate_about(base, up, math.radians(y)), f"yaw {y:g}") for y in yaws_deg]
        for f, lab in fronts:
            r = np.empty((3, 3))
            r[:, 2] = up
            r[:, 1] = -f  # the body faces -Y
            r[:, 0] = np.cross(r[:, 1], r[:, 2])
            rots.append(r)
            labels.append(f"up {nearest_axis(up)} ({up_name}), {lab}")
    return np.stack(rots), labels


def rotate_about(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation of v (3,) about a unit axis (3,) by angle (radians)."""
    return v * math.cos(angle) + np.cross(axis, v) * math.sin(angle) + axis * (axis @ v) * (1 - math.cos(angle))


def grid_lattice(points: np.ndarray, config: RegistrationConfig
                 ) -> tuple[np.ndarray, tuple[int, int, int], torch.Tensor, torch.Tensor]:
    """The nodes of a lattice of spacing config.grid_spacing around points (N, 3), grown by
    config.grid_padding. Returns the nodes (D*H*W, 3) in z, y, x order (for grid_sample), the
    shape (D, H, W) and the corners lo, hi (3,)."""
    lo = points.min(0) - config.grid_padding
    hi = points.max(0) + config.grid_padding
    n = np.maximum(np.ceil((hi - lo) / config.grid_spacing).astype(int) + 1, 2)
    axes = [np.linspace(lo[i], hi[i], n[i]) for i in range(3)]
    zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    query = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], 1)
    return (query, (int(n[2]), int(n[1]), int(n[0])), torch.tensor(lo, dtype=torch.float32),
            torch.tensor(hi, dtype=torch.float32))


def lattice_values(values: np.ndarray, shape: tuple[int, int, int]) -> torch.Tensor:
    """Values at the lattice nodes (D*H*W,) -> a grid (1, 1, D, H, W) for grid_sample."""
    return torch.tensor(values, dtype=torch.float32).reshape(shape)[None, None]


def winding_grid(vertices: np.ndarray, faces: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Winding numbers of the scan mesh, clipped to [0, 1], at query points (N, 3) (working frame)."""
    from gdna_cli.geometry import winding_numbers

    return np.clip(winding_numbers(vertices, faces, query), 0.0, 1.0)


def sample_grid(problem: Problem, grid: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Trilinear values of a lattice grid (1, 1, D, H, W) at points (B, N, 3) -> (B, N) (the
    border's value outside the box)."""
    g = (points - problem.grid_lo) / (problem.grid_hi - problem.grid_lo) * 2 - 1
    out = torch.nn.functional.grid_sample(grid.expand(points.shape[0], -1, -1, -1, -1), g[:, :, None, None, :],
                                          align_corners=True, padding_mode="border")
    return out[:, 0, :, 0, 0]


def inside_weight(problem: Problem, points: torch.Tensor) -> torch.Tensor:
    """Interpolated winding number in [0, 1] at points (B, N, 3) (0 outside the grid's box);
    0.5 everywhere for point clouds."""
    if problem.grid is None:
        return torch.full(points.shape[:-1], 0.5)
    boxed = ((points >= problem.grid_lo) & (points <= problem.grid_hi)).all(-1)
    return sample_grid(problem, problem.grid, points) * boxed


def grid_distance(problem: Problem, points: torch.Tensor) -> torch.Tensor:
    """Distance (B, N) of points (B, N, 3) to the nearest scan sample, from the distance grid:
    trilinear inside the grid's box, plus the distance to the box outside it."""
    boxed = torch.maximum(torch.minimum(points, problem.grid_hi), problem.grid_lo)
    gap = ((points - boxed) ** 2).sum(-1).clamp_min(1e-12).sqrt()
    return sample_grid(problem, problem.distance, boxed) + gap


# --------------------------------------------------------------------------------------
# The body, linear in betas around a point
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class LinearBody:
    """Rest vertices and joints linearised in betas around betas0 (B, 6).

    verts0: (B, V, 3); dverts: (B, 6, V, 3); joints0: (B, J, 3); djoints: (B, 6, J, 3).
    """

    betas0: torch.Tensor
    verts0: torch.Tensor
    dverts: torch.Tensor
    joints0: torch.Tensor
    djoints: torch.Tensor

    def rest(self, betas: torch.Tensor, index: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """betas (B, 6); index (n,) vertex subset or None -> rest vertices (B, n, 3), joints (B, J, 3)."""
        d = betas - self.betas0
        v0 = self.verts0 if index is None else self.verts0[:, index]
        dv = self.dverts if index is None else self.dverts[:, :, index]
        verts = v0 + torch.einsum("bk,bkvc->bvc", d, dv)
        return verts, self.rest_joints(betas)

    def rest_joints(self, betas: torch.Tensor) -> torch.Tensor:
        """betas (B, 6) -> rest joints (B, J, 3)."""
        return self.joints0 + torch.einsum("bk,bkjc->bjc", betas - self.betas0, self.djoints)


@torch.no_grad()
def linearise(body: BodyModel, betas: torch.Tensor, step: float) -> LinearBody:
    """Finite-difference Jacobians of Anny's rest shape at betas (B, 6), one batch of 7B bodies.

    Central differences where both sides are in [0, 1], one-sided at the bounds.
    """
    b = betas.shape[0]
    eye = torch.eye(6) * step
    plus = (betas[:, None] + eye).clamp(0, 1)
    minus = (betas[:, None] - eye).clamp(0, 1)
    batch = torch.cat([betas[:, None], plus, minus], 1).reshape(-1, 6)
    rest = body.rest(batch)
    v = rest.vertices.reshape(b, 13, -1, 3)
    j = rest.joints.reshape(b, 13, -1, 3)
    h = (plus - minus).diagonal(dim1=1, dim2=2)[:, :, None, None]  # (B, 6, 1, 1)
    dv = (v[:, 1:7] - v[:, 7:]) / h
    dj = (j[:, 1:7] - j[:, 7:]) / h
    return LinearBody(betas.clone(), v[:, 0], dv, j[:, 0], dj)


# --------------------------------------------------------------------------------------
# Optimisation
# --------------------------------------------------------------------------------------


def geman_mcclure(d: torch.Tensor, sigma: float) -> torch.Tensor:
    """rho(d) = d^2 / (d^2 + sigma^2), in [0, 1)."""
    d2 = d * d
    return d2 / (d2 + sigma * sigma)


# Threads for the registration's KD-tree work (scipy releases the GIL in it). The torch side stays on one thread
# (fit.full, cli: small batched tensors, as fast on one), but the trees and queries, 45 % of a registration on one
# thread, run two at a time: 36 -> 31 s on a scan of the held-out set, the same fit. A scipy ``workers`` argument
# was slower (42 s): it starts threads per call, and the calls are many and small.
KD_THREADS = 2


@functools.lru_cache(maxsize=1)
def _kd_pool():
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(KD_THREADS, thread_name_prefix="gdna-kdtree")


def nearest(query: np.ndarray, tree) -> np.ndarray:
    """Index of each query point's nearest neighbour in ``tree`` (one thread)."""
    return tree.query(query, k=1, workers=1)[1]


def nearest_split(query: np.ndarray, tree) -> np.ndarray:
    """:func:`nearest` with the queries split over the KD threads (each answer does not depend on the split)."""
    parts = np.array_split(query, KD_THREADS)
    return np.concatenate(list(_kd_pool().map(lambda q: nearest(q, tree), parts)))


def nearest_each(query: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(B, M) index of each query point's nearest neighbour among each set of points (B, n, 3); a tree per set, the
    sets spread over the KD threads."""
    from scipy.spatial import cKDTree

    return np.stack(list(_kd_pool().map(lambda p: nearest(query, cKDTree(p)), points)))


@dataclasses.dataclass
class State:
    """Per-hypothesis variables (B = hypotheses). delta: (B, 3); transl: (B, 3); pose: (B, J, 3);
    betas: (B, 6); log_k: (B,); up: (B,) up-hypothesis index (None: one up)."""

    rot0: torch.Tensor
    delta: torch.Tensor
    transl: torch.Tensor
    pose: torch.Tensor
    betas: torch.Tensor
    log_k: torch.Tensor
    labels: list[str]
    up: torch.Tensor | None = None

    def select(self, idx: list[int]) -> State:
        t = lambda x: x.detach()[idx].clone()  # noqa: E731
        return State(t(self.rot0), t(self.delta), t(self.transl), t(self.pose), t(self.betas), t(self.log_k),
                     [self.labels[i] for i in idx], None if self.up is None else self.up[idx].clone())

    def then(self, other: State) -> State:
        """This state's hypotheses followed by ``other``'s (both with an up index, or neither)."""
        c = lambda a, b: torch.cat([a.detach(), b.detach()])  # noqa: E731
        return State(c(self.rot0, other.rot0), c(self.delta, other.delta), c(self.transl, other.transl),
                     c(self.pose, other.pose), c(self.betas, other.betas), c(self.log_k, other.log_k),
                     self.labels + other.labels, None if self.up is None else c(self.up, other.up))


def survivors(losses: torch.Tensor, up: torch.Tensor | None, keep: int, each_up: int = 0) -> list[int]:
    """Indices of the hypotheses kept after a stage, lowest loss (B,) first: the ``keep`` best, and the
    ``each_up`` best of every up hypothesis (up: (B,) indices; None: one up) that are not among them, so
    no up is dropped on a coarse stage's loss alone."""
    order = torch.argsort(losses, stable=True).tolist()
    if each_up <= 0 or up is None:
        return order[:keep]
    counts: collections.Counter = collections.Counter()
    kept = []
    for rank, i in enumerate(order):
        if rank < keep or counts[int(up[i])] < each_up:
            counts[int(up[i])] += 1
            kept.append(i)
    return kept


def world_points(body: BodyModel, lin: LinearBody, state: State, index: torch.Tensor | None,
                 movable: torch.Tensor) -> torch.Tensor:
    """Working-frame body points (B, n, 3) of every hypothesis (vertex subset ``index`` or all)."""
    verts, joints = lin.rest(state.betas, index)
    pose = state.pose * movable[None, :, None]  # the root's rotation is the global rotation
    zeros = torch.zeros(pose.shape[0], 3)
    transforms = forward_kinematics(pose, zeros, joints, body.parents)
    weights = body.skinning_weights if index is None else body.skinning_weights[index]
    posed = linear_blend_skinning(verts, weights, transforms) - joints[:, :1]
    rot = state.rot0 @ rotvec_to_matrix(state.delta)
    return state.log_k.exp()[:, None, None] * (posed @ rot.transpose(1, 2)) + state.transl[:, None]


@dataclasses.dataclass
class Priors:
    """limits: (J,) max rotation angle per bone; axis_lo, axis_hi: (J, 3) the range of each
    rotation-vector component per bone (a spine twist the library never makes stays out even
    where the angle is allowed); hinge_index: (K,) knee and elbow bones;
    hinge_flex, hinge_side: (K, 3) their flexion axes and sideways-bend axes (world-aligned);
    flex_min, side_max: (K,) the lowest flexion and the largest sideways bend allowed (rad)."""

    limits: torch.Tensor
    axis_lo: torch.Tensor
    axis_hi: torch.Tensor
    hinge_index: torch.Tensor
    hinge_flex: torch.Tensor
    hinge_side: torch.Tensor
    flex_min: torch.Tensor
    side_max: torch.Tensor


# Hinge bones, the bone they point to, and where flexion moves them: the shin backward (+Y),
# the forearm forward (-Y) (docs/formats.md: +X bends a knee).
HINGES = (("LeftLeg", "LeftFoot", 1.0), ("RightLeg", "RightFoot", 1.0),
          ("LeftForeArm", "LeftHand", -1.0), ("RightForeArm", "RightHand", -1.0))

_PRIORS: dict = {}


def make_priors(body: BodyModel, config: RegistrationConfig = RegistrationConfig()) -> Priors:
    """Joint limits and hinge ranges from the pose library (config.limit_poses) widened by
    config.limit_margin_rad; hinge axes from the neutral body's rest bone directions."""
    key = (id(body), config.limit_poses, config.limit_margin_rad)
    if key in _PRIORS:
        return _PRIORS[key]
    from gdna_cli.formats.poses import load_library_pose

    joints = body.rest(body.neutral_betas()).joints[0]
    idx, flex, side = [], [], []
    for bone, child, toward in HINGES:
        j, c = body.bone_index(bone), body.bone_index(child)
        d = torch.nn.functional.normalize(joints[c] - joints[j], dim=0)
        a = torch.nn.functional.normalize(torch.linalg.cross(d, torch.tensor([0.0, toward, 0.0])), dim=0)
        idx.append(j)
        flex.append(a)
        side.append(torch.linalg.cross(d, a))
    flex_t, side_t, index = torch.stack(flex), torch.stack(side), torch.tensor(idx)
    library = torch.cat([torch.as_tensor(np.asarray(load_library_pose(n, bone_names=body.bone_names).rotvec), dtype=torch.float32)
                         for n in config.limit_poses])  # (T, J, 3)
    margin = config.limit_margin_rad
    limits = library.norm(dim=-1).amax(0) + margin
    limits[0] = math.inf  # the root's rotation is the global rotation
    lo, hi = library.amin(0) - margin, library.amax(0) + margin  # (J, 3) per rotation-vector axis
    lo[0], hi[0] = -math.inf, math.inf
    hinge = library[:, index]
    flex_min = (hinge * flex_t).sum(-1).amin(0) - margin
    side_max = (hinge * side_t).sum(-1).abs().amax(0) + margin
    _PRIORS[key] = Priors(limits, lo, hi, index, flex_t, side_t, flex_min, side_max)
    return _PRIORS[key]


def start_poses(body: BodyModel, config: RegistrationConfig) -> dict[str, np.ndarray]:
    """The start poses of config.start_poses: library names or names of config.start_bends. Each (J, 3)."""
    from gdna_cli.formats.poses import load_library_pose

    bends = dict(config.start_bends)
    out = {}
    for name in config.start_poses:
        if name in bends:
            pose = np.zeros((body.num_bones, 3), np.float32)
            for bone, axis, angle in bends[name]:
                pose[body.bone_index(bone), axis] = angle
        else:
            pose = np.asarray(load_library_pose(name).rotvec[0], np.float32)
        out[name] = pose
    if config.library_starts > 0:
        out.update(library_starts(body, config, list(out.values())))
    return out


# Bones whose rotations tell start poses apart (the limbs that move most of the surface).
LIMB_BONES = ("LeftArm", "RightArm", "LeftForeArm", "RightForeArm", "LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg",
              "LowerBack", "Spine")


def library_starts(body: BodyModel, config: RegistrationConfig, chosen: list[np.ndarray]) -> dict[str, np.ndarray]:
    """config.library_starts library frames farthest (limb rotations, Euclidean) from the
    chosen poses and each other; the root rotation zeroed. Names "library:<pose>[<frame>]"."""
    from gdna_cli.formats.poses import load_library_pose

    limbs = [body.bone_index(b) for b in LIMB_BONES]
    frames, names = [], []
    for n in config.limit_poses:
        rv = np.asarray(load_library_pose(n, bone_names=body.bone_names).rotvec, np.float32)
        frames.append(rv)
        names += [f"library:{n}[{t}]" for t in range(len(rv))]
    lib = np.concatenate(frames)
    feats = lib[:, limbs].reshape(len(lib), -1)
    dist = np.min([np.linalg.norm(feats - c[limbs].reshape(-1), axis=1) for c in chosen], axis=0)
    out = {}
    for _ in range(config.library_starts):
        i = int(np.argmax(dist))
        pose = lib[i].copy()
        pose[0] = 0.0
        out[names[i]] = pose
        dist = np.minimum(dist, np.linalg.norm(feats - feats[i], axis=1))
    return out


# The spine chain whose segments make the torso capsule, and the joints kept out of it.
TORSO_CHAIN = ("Hips", "LowerBack", "Spine", "Spine1", "Neck")
CLEARANCE_JOINTS = ("LeftForeArm", "RightForeArm", "LeftHand", "RightHand")


def segment_distance(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance of points (..., 3) to the segments a-b (..., 3) (broadcast)."""
    ab = b - a
    t = (((points - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0, 1)
    return (points - (a + t[..., None] * ab)).norm(dim=-1)


def torso_clearance(body: BodyModel, lin: LinearBody, state: State, movable: torch.Tensor,
                    radius: float) -> torch.Tensor:
    """(B,) sum of squared depths (m^2) of the elbows and wrists inside the capsule of the given
    radius around the posed spine chain (Hips to Neck). movable: (J,) as in world_points."""
    joints = lin.rest_joints(state.betas)
    transforms = forward_kinematics(state.pose * movable[None, :, None], torch.zeros(joints.shape[0], 3), joints,
                                    body.parents)
    posed = body.posed_joints(joints, transforms)  # (B, J, 3)
    chain = posed[:, [body.bone_index(n) for n in TORSO_CHAIN]]
    points = posed[:, [body.bone_index(n) for n in CLEARANCE_JOINTS]]
    d = segment_distance(points[:, :, None], chain[:, None, :-1], chain[:, None, 1:]).amin(2)  # (B, Q)
    return (torch.relu(radius - d) ** 2).sum(1)


def pose_prior(state: State, config: RegistrationConfig, priors: Priors) -> torch.Tensor:
    """(B,) pose prior, joint limits, hinge constraints and betas prior."""
    angle = state.pose.norm(dim=-1)  # (B, J)
    hinge = state.pose[:, priors.hinge_index]  # (B, K, 3)
    flex = (hinge * priors.hinge_flex).sum(-1)
    side = (hinge * priors.hinge_side).sum(-1)
    return (config.weight_pose * (state.pose[:, 1:] ** 2).sum((1, 2))
            + config.weight_limits * ((torch.relu(angle - priors.limits) ** 2).sum(1)
                                      + (torch.relu(priors.axis_lo - state.pose) ** 2).sum((1, 2))
                                      + (torch.relu(state.pose - priors.axis_hi) ** 2).sum((1, 2)))
            + config.weight_hinge * ((torch.relu(priors.flex_min - flex) ** 2).sum(1)
                                     + (torch.relu(side.abs() - priors.side_max) ** 2).sum(1))
            + config.weight_betas * ((state.betas - 0.5) ** 2).sum(1))


@functools.cache
def one_to_one_matchings(e: int, t: int) -> torch.Tensor:
    """(P, T) every way to give each of t scan tips its own one of e body tips (P = e! / (e - t)!)."""
    return torch.tensor(list(itertools.permutations(range(e), t)))


def tips_term(body_tips: torch.Tensor, scan_tips: torch.Tensor, sigma: float, tolerance: float = 0.0) -> torch.Tensor:
    """(B,) mean Geman-McClure distance, less the tolerance (m), of the scan tips (T, 3) to the body
    tips (B, E, 3), T <= E, each scan tip matched to its own body tip (the best one-to-one matching;
    body tips left over cost nothing: a hand against the hip is no extremity of the scan)."""
    e, t = body_tips.shape[1], scan_tips.shape[0]
    d = torch.cdist(body_tips, scan_tips[None].expand(body_tips.shape[0], -1, -1))  # (B, E, T)
    d = torch.relu(d - tolerance)
    matchings = one_to_one_matchings(e, t)
    cost = geman_mcclure(d[:, matchings, torch.arange(t)], sigma).sum(2)  # (B, P)
    return cost.amin(1) / t


def stage_losses(problem: Problem, config: RegistrationConfig, stage: StageConfig, pts: torch.Tensor,
                 scan_sub: torch.Tensor, scan_tree, state: State, priors: Priors,
                 tip_pts: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) loss of every hypothesis. pts: (B, n, 3) body points; scan_sub: (M, 3) scan samples;
    tip_pts: (B, E, 3) the body's tips (with stage.weight_tips > 0 and scan tips found)."""
    b, n, _ = pts.shape
    if stage.grid_distance:
        d_bs = grid_distance(problem, pts)
    else:
        nn = torch.from_numpy(nearest_split(pts.detach().reshape(-1, 3).numpy(), scan_tree)).reshape(b, n)
        d_bs = (pts - problem.points[nn]).norm(dim=-1)  # (B, n)
    w = inside_weight(problem, pts.detach())
    sig_out = stage.sigma * config.outside_sigma_factor
    body_term = (config.weight_outside * (1 - w) * geman_mcclure(d_bs, sig_out)
                 + config.weight_inside * w * geman_mcclure(d_bs, stage.sigma)).mean(1)
    sub, body_np = scan_sub.numpy(), pts.detach().numpy()
    idx = torch.from_numpy(nearest_each(sub, body_np))  # (B, M)
    rows = (idx + n * torch.arange(b)[:, None]).reshape(-1)  # into the (B n, 3) points
    d = (scan_sub[None] - pts.reshape(-1, 3).index_select(0, rows).reshape(b, -1, 3)).norm(dim=-1)  # (B, M) at once
    scan_term = config.weight_scan_to_body * geman_mcclure(d, stage.sigma * config.scan_sigma_factor).mean(1)
    total = body_term + scan_term + pose_prior(state, config, priors)
    if tip_pts is not None:
        total = total + stage.weight_tips * tips_term(tip_pts, problem.tips, config.tip_sigma, config.tip_tolerance)
    return total


def run_stage(body: BodyModel, problem: Problem, config: RegistrationConfig, stage: StageConfig, state: State,
              free_scale: bool, rng: np.random.Generator, betas_range: tuple[torch.Tensor, torch.Tensor] | None = None
              ) -> tuple[State, torch.Tensor]:
    """Optimise every hypothesis of ``state`` for one stage; returns the state and (B,) final losses.
    betas_range: (6,) lowest and highest betas after every step (None: Anny's whole range, 0 to 1)."""
    from scipy.spatial import cKDTree

    low, high = (torch.zeros(6), torch.ones(6)) if betas_range is None else betas_range

    lin = linearise_unique(body, state.betas, config.betas_fd_step)
    index = None if stage.body_points <= 0 or stage.body_points >= body.num_vertices else torch.from_numpy(
        np.sort(rng.choice(body.num_vertices, stage.body_points, replace=False)))
    m = min(stage.scan_points, len(problem.points))
    scan_sub = problem.points[torch.from_numpy(rng.choice(len(problem.points), m, replace=False))]
    scan_tree = cKDTree(problem.points.numpy())
    priors = make_priors(body, config)
    movable = torch.ones(body.num_bones)
    movable[0] = 0.0
    groups = [(state.delta, stage.lr_rot), (state.transl, stage.lr_transl)]
    if stage.lr_pose > 0:
        groups.append((state.pose, stage.lr_pose))
    if stage.lr_betas > 0 and not free_scale:
        groups.append((state.betas, stage.lr_betas))
    if free_scale:
        groups.append((state.log_k, stage.lr_transl))
    for p, _ in groups:
        p.requires_grad_(True)
    opt = torch.optim.Adam([{"params": [p], "lr": lr} for p, lr in groups])
    tips = body_tips(body, config) if stage.weight_tips > 0 and len(problem.tips) else None

    def losses() -> torch.Tensor:
        pts = world_points(body, lin, state, index, movable)
        tip_pts = None if tips is None else world_points(body, lin, state, tips, movable)
        total = stage_losses(problem, config, stage, pts, scan_sub, scan_tree, state, priors, tip_pts)
        if config.weight_clearance > 0:
            clearance = torso_clearance(body, lin, state, movable, config.clearance_radius)
            total = total + config.weight_clearance * clearance
        return total

    for step in range(stage.steps):
        if stage.relinearise_every > 0 and step > 0 and step % stage.relinearise_every == 0:
            lin = linearise_unique(body, state.betas, config.betas_fd_step)
        opt.zero_grad()
        losses().sum().backward()
        opt.step()
        with torch.no_grad():
            state.betas.clamp_(low, high)
    if stage.relinearise_every > 0:
        lin = linearise_unique(body, state.betas, config.betas_fd_step)
    with torch.no_grad():
        final = losses()
    for p, _ in groups:
        p.requires_grad_(False)
    return state, final.detach()


def linearise_unique(body: BodyModel, betas: torch.Tensor, step: float) -> LinearBody:
    """Linearise once per distinct betas row (the first stage's hypotheses all share one)."""
    betas = betas.detach()
    if (betas == betas[:1]).all():
        one = linearise(body, betas[:1], step)
        b = betas.shape[0]
        return LinearBody(betas.clone(), one.verts0.expand(b, -1, -1), one.dverts.expand(b, -1, -1, -1),
                          one.joints0.expand(b, -1, -1), one.djoints.expand(b, -1, -1, -1))
    return linearise(body, betas, step)


# The limbs the limb search re-places, and the bones of each that the start poses set.
LIMB_CHAINS = (("left arm", ("LeftArm", "LeftForeArm")), ("right arm", ("RightArm", "RightForeArm")),
               ("left leg", ("LeftUpLeg", "LeftLeg")), ("right leg", ("RightUpLeg", "RightLeg")))


def limb_variants(body: BodyModel, state: State, starts: dict[str, torch.Tensor] | dict[str, np.ndarray],
                  tolerance: float = 1e-3) -> State:
    """The first hypothesis of ``state`` and copies of it with one limb in another start pose's configuration.

    starts: name -> (J, 3) start poses; each limb (LIMB_CHAINS) takes every distinct configuration of its bones
    among them other than its own (rotation vectors within ``tolerance`` count as one). Returns a State of
    1 + V hypotheses, the unchanged one first; labels say which limb took which start's configuration.
    """
    variants: list[tuple[str, list[int], torch.Tensor]] = []
    for limb, bones in LIMB_CHAINS:
        idx = [body.bone_index(b) for b in bones]
        seen = [state.pose[0, idx].detach()]  # the hypothesis' own configuration is no variant
        for name, pose in starts.items():
            config = torch.as_tensor(np.asarray(pose), dtype=torch.float32)[idx]
            if any((config - c).abs().max() <= tolerance for c in seen):
                continue
            seen.append(config)
            variants.append((f"{limb} as in {name}", idx, config))
    out = state.select([0] * (1 + len(variants)))
    for row, (label, idx, config) in enumerate(variants, start=1):
        out.pose[row, idx] = config
        out.labels[row] = f"{out.labels[0]}; {label}"
    return out


def search_limbs(body: BodyModel, problem: Problem, config: RegistrationConfig, state: State, free_scale: bool,
                 rng: np.random.Generator) -> tuple[State, bool, float]:
    """Try the best hypothesis of ``state`` with each limb re-placed (:func:`limb_variants` of the start poses),
    optimised by config.limb_stage alongside the unchanged one. The lowest loss replaces the best hypothesis;
    other survivors (of other up hypotheses) go on after it unchanged. Returns the state, whether a re-placed
    limb won, and the winner's loss."""
    variants = limb_variants(body, state, start_poses(body, config))
    variants, losses = run_stage(body, problem, config, config.limb_stage, variants, free_scale, rng)
    best = int(torch.argmin(losses))
    if best == 0:
        return state, False, float(losses[0])
    merged = variants.select([best]).then(state.select(list(range(1, len(state.labels)))))
    return merged, True, float(losses[best])


def run_and_keep(body: BodyModel, problem: Problem, config: RegistrationConfig, stage: StageConfig, state: State,
                 free_scale: bool, rng: np.random.Generator) -> tuple[State, float]:
    """:func:`run_stage`, then only the stage's survivors (best first) and the best one's loss."""
    state, losses = run_stage(body, problem, config, stage, state, free_scale, rng)
    order = survivors(losses, state.up, stage.keep, stage.keep_each_up)
    return state.select(order), float(losses[order[0]])


def register(body: BodyModel, problem: Problem, config: RegistrationConfig, progress=None) -> Fit:
    """Run all stages over the hypotheses of ``problem``, keeping the best few after each."""
    import time

    h = problem.hyp_rot.shape[0]
    state = State(rot0=problem.hyp_rot.clone(), delta=torch.zeros(h, 3), transl=torch.zeros(h, 3),
                  pose=problem.hyp_pose.clone(), betas=torch.full((h, 6), 0.5), log_k=torch.zeros(h),
                  labels=list(problem.hyp_labels), up=problem.hyp_up.clone())
    free_scale = problem.units == "free"
    rng = np.random.default_rng(config.seed)
    seconds = {}
    for stage in config.stages:
        start = time.perf_counter()
        state, best_loss = run_and_keep(body, problem, config, stage, state, free_scale, rng)
        seconds[stage.name] = round(time.perf_counter() - start, 2)
        if progress is not None:
            progress(stage.name, best_loss, state.labels[0])
        if stage.name == config.limb_search_after:
            start = time.perf_counter()
            state, changed, best_loss = search_limbs(body, problem, config, state, free_scale, rng)
            if changed:  # the re-placed limb settles with the stage's own settings
                state, best_loss = run_and_keep(body, problem, config, stage, state, free_scale, rng)
            seconds[config.limb_stage.name] = round(time.perf_counter() - start, 2)
            if progress is not None:
                progress(config.limb_stage.name, best_loss, state.labels[0])
    return fit_of_state(body, state, best_loss, seconds)


def fit_of_state(body: BodyModel, state: State, loss: float, seconds: dict) -> Fit:
    """The first hypothesis of ``state`` as a :class:`Fit` (the root joint's place becomes the body's transl)."""
    rot = state.rot0[0] @ rotvec_to_matrix(state.delta[0])
    k = float(state.log_k[0].exp())
    joints0 = body.rest(state.betas[:1]).joints[0, 0]
    pose = state.pose[0].clone()
    pose[0] = 0.0
    transl = state.transl[0] - k * rot @ joints0
    return Fit(betas=state.betas[0].clone(), rotvec=pose, rot=rot, transl=transl, k=k, loss=loss,
               label=state.labels[0], stage_seconds=seconds)


def refine_within(body: BodyModel, problem: Problem, config: RegistrationConfig, fit: Fit, low: torch.Tensor,
                  high: torch.Tensor) -> Fit:
    """``fit`` with its betas moved into [low, high] (6,) and the last stage (``refine``) run again from there,
    the betas kept in that range: the root joint stays where it was, the pose and transform settle around the
    changed body. For a model trained on betas in that range only (gdna_cli.fit.full)."""
    import time

    start = time.perf_counter()
    joints0 = body.rest(fit.betas[None]).joints[0, 0]
    state = State(rot0=fit.rot[None].clone(), delta=torch.zeros(1, 3), transl=(fit.transl + fit.k * fit.rot @ joints0)[None],
                  pose=fit.rotvec[None].clone(), betas=fit.betas.clamp(low, high)[None].clone(),
                  log_k=torch.full((1,), math.log(fit.k)), labels=[fit.label])
    stage = config.stages[-1]
    state, losses = run_stage(body, problem, config, stage, state, problem.units == "free",
                              np.random.default_rng(config.seed), (low, high))
    return fit_of_state(body, state, float(losses[0]), {stage.name + " (within)": round(time.perf_counter() - start, 2)})


@torch.no_grad()
def fitted_vertices(body: BodyModel, fit: Fit) -> torch.Tensor:
    """The fitted body's vertices (V, 3) in the working frame, with the exact body model."""
    b = body.posed_vertices(fit.betas[None], fit.rotvec[None], torch.zeros(1, 3))[0]
    return fit.k * b @ fit.rot.T + fit.transl


def normalised_params(body: BodyModel, fit: Fit, problem: Problem, perm: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Params in the normalised frame x_n = s_f P x (s_f = scale / k metres per scan unit).

    Returns rotvec (J, 3) with the root rotation, transl (3,) in the pose-file convention, s_f.
    """
    s_f = problem.scale / fit.k
    p = torch.tensor(perm, dtype=torch.float32)
    r = p @ fit.rot  # body -> normalised
    # x_w = k R b + T and x_w = s (x - c) give x_n = s_f P x = P R b + P (T / k + s_f c).
    t = p @ (fit.transl / fit.k + s_f * torch.tensor(problem.centre, dtype=torch.float32))
    h0 = body.rest(fit.betas[None]).joints[0, 0]
    rotvec = fit.rotvec.clone()
    rotvec[0] = matrix_to_rotvec(r)
    transl = t - h0 + r @ h0  # A_0 = [R | h0 + transl - R h0] = [R | t]
    return rotvec.numpy(), transl.numpy(), s_f
