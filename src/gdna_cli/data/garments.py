"""Garments as offset fields over the canonical body, for synthetic clothed scans.

The clothed surface is the zero level of ``s(x) = s_body(x) - o(p(x))`` unioned with a few
free volumes (shoes and long hair here; loose shells in ``shells.py``; hood, ponytail and a cap's
peak in ``headwear.py``; ``outfits.py`` draws the families together), where ``s_body`` is the body's signed distance (negative
inside), ``p(x)`` the closest body point and ``o >= 0`` the garment offset there. Because
``o >= 0`` the clothes contain the body by construction.

Each garment family is a small dataclass drawn from a random generator; ``offset(frame, q)``
returns its offset (N,) at body points. Coverage uses analytic body coordinates (position along
the arm and leg chains, height on the torso) blended by skinning-weight groups, so hems are
crisp lines rather than mesh-edge staircases. Folds are sums of sinusoids in those coordinates
with random frequency, phase and amplitude: they are a property of the garment, never of the
pose. See ../shared/design/synth-notes.md for the approach.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np

from gdna_cli.geometry import vertex_normals

MM = 1e-3

# Garment labels stored per vertex in gt/<id>.npz.
# New families are appended, so the indices of older gt files keep their meaning (each file also
# stores its label_names).
LABELS = ("skin", "tight-top", "t-shirt", "jacket", "shorts", "trousers", "skirt", "hair-short", "hair-long", "shoes",
          "dress", "long-coat", "hoodie", "wide-trousers", "tank-top", "hair-ponytail", "hat")
LABEL = {name: i for i, name in enumerate(LABELS)}

# Skinning-weight groups: a body point belongs to a group by the sum of its weights on these bones.
GROUPS = {
    "torso": ("Hips", "LHipJoint", "RHipJoint", "LowerBack", "Spine", "Spine1", "LeftShoulder", "RightShoulder"),
    "head": ("Neck", "Neck1", "Head"),
    "arm.L": ("LeftArm", "LeftForeArm"),
    "arm.R": ("RightArm", "RightForeArm"),
    "hand.L": ("LeftHand", "LThumb", "LeftFingerBase", "LeftHandFinger1"),
    "hand.R": ("RightHand", "RThumb", "RightFingerBase", "RightHandFinger1"),
    "leg.L": ("LeftUpLeg", "LeftLeg"),
    "leg.R": ("RightUpLeg", "RightLeg"),
    "foot.L": ("LeftFoot", "LeftToeBase"),
    "foot.R": ("RightFoot", "RightToeBase"),
}
SIDES = ("L", "R")
_SIDE_PREFIX = {"L": "Left", "R": "Right"}

# Width of the smooth step that makes a hem (metres along the body coordinate).
HEM_WIDTH = 3 * MM
# Coverage is blended over groups, then thresholded here with this softness: crisp but smooth.
COVERAGE_THRESHOLD = 0.5
COVERAGE_SOFTNESS = 0.15
# Half-width (m) of the rolled lip at hems: wider than a voxel so it does not alias into steps.
HEM_LIP_WIDTH = 7 * MM
# Folds come in patches: their amplitude is modulated by smooth noise between these fractions.
FOLD_PATCH_FLOOR = 0.25
# Folds concentrate near joints: this fraction of the amplitude remains away from them.
FOLD_BASELINE = 0.2
# Free volumes are evaluated only within their bounding sphere plus this margin; farther points
# get FAR_DISTANCE, which leaves min-unions unchanged (MISE's coarsest band is ~41 mm < margin).
VOLUME_MARGIN = 0.06
FAR_DISTANCE = 1.0
# Group weights below this do not move a point's offset visibly; such points skip the limb maths.
LIMB_WEIGHT_EPS = 1e-4
# A sleeve "length" that covers no part of the arm (tank tops, sleeveless dresses).
NO_SLEEVE = -1.0
# Armholes are spheres around the shoulder joint, dropped by this much so a strap stays on top (m).
ARMHOLE_DROP = 0.03
# A scoop neckline is a U this wide (half, m) that reaches full depth this far in front of the neck.
SCOOP_HALF_WIDTH = 0.09
SCOOP_FRONT_DEPTH = 0.06
# Share of dresses without sleeves (the rest have short sleeves); our choice.
DRESS_SLEEVELESS = 0.5
# A hat's lower edge: the width of its step, in cosine units around the head centre.
HAT_EDGE_WIDTH = 0.02


def smoothstep(x: np.ndarray, edge0: float, edge1: float) -> np.ndarray:
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def below(x: np.ndarray, limit, width: float = HEM_WIDTH) -> np.ndarray:
    """1 where x < limit, 0 above, with a smooth hem of the given width."""
    return 1.0 - smoothstep(x, limit - width / 2, limit + width / 2)


# --------------------------------------------------------------------------------------
# The canonical body and its coordinates
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class BodyFrame:
    """The canonical body a subject's garments are built on.

    vertices (V, 3), faces (F, 3), normals (V, 3), groups (V, G) in the order of GROUPS,
    joints: name -> (3,) canonical joint position (bone head), tails: name -> (3,) bone tail,
    weights (V, J): the body's skinning weights over ``bone_names``, to_rest (J, 4, 4): each bone's
    rigid motion from the canonical pose back to the rest pose (loose shells are designed there).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    groups: np.ndarray
    joints: dict[str, np.ndarray]
    tails: dict[str, np.ndarray]
    weights: np.ndarray | None = None
    bone_names: tuple[str, ...] = ()
    to_rest: np.ndarray | None = None

    @staticmethod
    def from_arrays(vertices, faces, weights, bone_names, joints, tails, to_rest=None) -> BodyFrame:
        index = {n: i for i, n in enumerate(bone_names)}
        groups = np.stack([weights[:, [index[b] for b in bones]].sum(1) for bones in GROUPS.values()], 1)
        return BodyFrame(
            vertices=np.asarray(vertices, np.float64),
            faces=np.asarray(faces, np.int64),
            normals=vertex_normals(vertices, faces, weighting="angle"),  # as trimesh computes them
            groups=groups,
            joints={n: np.asarray(joints[i], np.float64) for n, i in index.items()},
            tails={n: np.asarray(tails[i], np.float64) for n, i in index.items()},
            weights=np.asarray(weights, np.float64),
            bone_names=tuple(bone_names),
            to_rest=None if to_rest is None else np.asarray(to_rest, np.float64),
        )

    def rest_points(self, points: np.ndarray, vertex: np.ndarray) -> np.ndarray:
        """Canonical points (N, 3) carried to the rest pose with the weights of body vertices vertex (N,)."""
        w = self.weights[vertex]  # (N, J)
        homo = np.concatenate([points, np.ones((len(points), 1))], 1)
        per_bone = np.einsum("jab,nb->nja", self.to_rest[:, :3, :], homo)  # (N, J, 3)
        return (w[..., None] * per_bone).sum(1)

    def trunk_mask(self, threshold: float = 0.5) -> np.ndarray:
        """Body vertices (V,) of the torso and legs, not arms, hands or head (what a skirt must contain)."""
        gi = self.group_index
        return self.groups[:, [gi["torso"], gi["leg.L"], gi["leg.R"], gi["foot.L"], gi["foot.R"]]].sum(1) > threshold

    def chain(self, side: str, limb: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The joint chain of an arm (shoulder, elbow, wrist) or leg (hip, knee, ankle)."""
        p = _SIDE_PREFIX[side]
        names = (f"{p}Arm", f"{p}ForeArm", f"{p}Hand") if limb == "arm" else (f"{p}UpLeg", f"{p}Leg", f"{p}Foot")
        return tuple(self.joints[n] for n in names)  # type: ignore[return-value]

    @property
    def group_index(self) -> dict[str, int]:
        return {g: i for i, g in enumerate(GROUPS)}


@dataclasses.dataclass
class Query:
    """Body points where garment offsets are evaluated.

    points (N, 3): closest body points; normals (N, 3): body normals there; groups (N, G).
    Limb coordinates are computed once per query: ``limb_t[(side, limb)]`` (N,) runs from 0 at
    the shoulder/hip to 1 at the wrist/ankle, and ``limb_angle`` is the angle around the limb.
    """

    points: np.ndarray
    normals: np.ndarray
    groups: np.ndarray
    limb_t: dict
    limb_angle: dict
    limb_length: dict

    @staticmethod
    def at(frame: BodyFrame, points: np.ndarray, faces_index: np.ndarray, bary: np.ndarray) -> Query:
        """Interpolate the body attributes at points given by face index (N,) and barycentrics (N, 3)."""
        tri = frame.faces[faces_index]  # (N, 3)
        normals = (frame.normals[tri] * bary[..., None]).sum(1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
        groups = (frame.groups[tri] * bary[..., None]).sum(1)
        limb_t, limb_angle, limb_length = {}, {}, {}
        gi = frame.group_index
        for side in SIDES:
            for limb, end in (("arm", "hand"), ("leg", "foot")):
                a, b, c = frame.chain(side, limb)
                # Only points weighted to this limb use its coordinates; skip the rest (cost).
                sel = np.flatnonzero(groups[:, gi[f"{limb}.{side}"]] + groups[:, gi[f"{end}.{side}"]] > LIMB_WEIGHT_EPS)
                t, ang = np.zeros(len(points)), np.zeros(len(points))
                t[sel], ang[sel] = chain_coordinates(points[sel], a, b, c)
                limb_t[(side, limb)] = t
                limb_angle[(side, limb)] = ang
                limb_length[(side, limb)] = float(np.linalg.norm(b - a) + np.linalg.norm(c - b))
        return Query(points, normals, groups, limb_t, limb_angle, limb_length)

    @staticmethod
    def at_vertices(frame: BodyFrame, vertex: np.ndarray) -> Query:
        """The body attributes at its own vertices vertex (N,) (a face through each, one-hot barycentrics)."""
        face_of = np.zeros(len(frame.vertices), np.int64)
        corner = np.zeros(len(frame.vertices), np.int64)
        for k in range(3):
            face_of[frame.faces[:, k]] = np.arange(len(frame.faces))
            corner[frame.faces[:, k]] = k
        bary = np.eye(3)[corner[vertex]]
        return Query.at(frame, frame.vertices[vertex], face_of[vertex], bary)

    def group(self, frame: BodyFrame, name: str) -> np.ndarray:
        return self.groups[:, frame.group_index[name]]

    def subset(self, sel: np.ndarray) -> Query:
        """The query at points sel (M,) only."""
        return Query(self.points[sel], self.normals[sel], self.groups[sel], {k: v[sel] for k, v in self.limb_t.items()},
                     {k: v[sel] for k, v in self.limb_angle.items()}, self.limb_length)


def chain_coordinates(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position along a two-segment chain a-b-c and angle around it.

    p: (N, 3). Returns t (N,): arclength from a divided by the chain length (may leave [0, 1]),
    and the angle (N,) of p around the nearest segment's axis, in [-pi, pi].
    """
    l1, l2 = np.linalg.norm(b - a), np.linalg.norm(c - b)
    best_d = np.full(len(p), np.inf)
    t = np.zeros(len(p))
    angle = np.zeros(len(p))
    for start, end, offset, length, first, last in ((a, b, 0.0, l1, True, False), (b, c, l1, l2, False, True)):
        axis = (end - start) / length
        s = (p - start) @ axis
        s_clamped = np.clip(s, -np.inf if first else 0.0, np.inf if last else length)
        foot = start + s_clamped[:, None] * axis
        radial = p - foot
        d = np.linalg.norm(radial, axis=1)
        e1 = np.cross(axis, [0.0, 1.0, 0.0])
        e1 = e1 / (np.linalg.norm(e1) + 1e-12) if np.linalg.norm(e1) > 1e-6 else np.cross(axis, [1.0, 0.0, 0.0])
        e2 = np.cross(axis, e1)
        better = d < best_d
        best_d = np.where(better, d, best_d)
        t = np.where(better, (offset + s_clamped + (s - s_clamped)) / (l1 + l2), t)
        angle = np.where(better, np.arctan2(radial @ e2, radial @ e1), angle)
    return t, angle


# --------------------------------------------------------------------------------------
# Folds and noise
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class FoldBank:
    """Sums of sinusoids with random frequency (1/m), phase and amplitude (m)."""

    freq: np.ndarray
    phase: np.ndarray
    amp: np.ndarray
    wobble: np.ndarray  # angular modulation so rings are not perfect circles
    wobble_phase: np.ndarray
    direction: np.ndarray  # (K, 3) for planar drapes

    @staticmethod
    def draw(rng: np.random.Generator, count: int, relief: float, wavelength: tuple[float, float]) -> FoldBank:
        """relief: total half-amplitude (m) shared among the count components."""
        share = rng.dirichlet(np.ones(count))
        d = rng.normal(size=(count, 3)) * np.array([1.0, 0.3, 1.0])
        return FoldBank(
            freq=2 * np.pi / rng.uniform(*wavelength, count),
            phase=rng.uniform(0, 2 * np.pi, count),
            amp=relief * share,
            wobble=rng.uniform(0.3, 1.6, count),
            wobble_phase=rng.uniform(0, 2 * np.pi, count),
            direction=d / np.linalg.norm(d, axis=1, keepdims=True),
        )

    def rings(self, axial: np.ndarray, angle: np.ndarray) -> np.ndarray:
        """Folds around a limb: axial (N,) metres along it, angle (N,) around it."""
        arg = axial[:, None] * self.freq + self.phase + self.wobble * np.sin(angle[:, None] + self.wobble_phase)
        return (np.sin(arg) * self.amp).sum(1)

    def planes(self, points: np.ndarray) -> np.ndarray:
        """Drapes along random directions: points (N, 3)."""
        arg = (points @ self.direction.T) * self.freq + self.phase
        return (np.sin(arg) * self.amp).sum(1)


@dataclasses.dataclass
class ValueNoise:
    """Smooth 3D value noise: random values on a lattice, trilinearly interpolated."""

    values: np.ndarray  # (n, n, n)
    cell: float
    origin: np.ndarray
    amp: float

    @staticmethod
    def draw(rng: np.random.Generator, cell: float, amp: float, extent: float = 2.5, origin=(-1.25, -1.25, -1.25)) -> ValueNoise:
        n = int(math.ceil(extent / cell)) + 2
        return ValueNoise(rng.uniform(-1, 1, (n, n, n)), cell, np.asarray(origin, np.float64), amp)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        u = (p - self.origin) / self.cell
        i = np.clip(np.floor(u).astype(np.int64), 0, self.values.shape[0] - 2)
        f = u - i
        f = f * f * (3 - 2 * f)
        out = np.zeros(len(p))
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) * (f[:, 2] if dz else 1 - f[:, 2])
                    out += w * self.values[i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz]
        return self.amp * out


# --------------------------------------------------------------------------------------
# Garment families
# --------------------------------------------------------------------------------------


def patchy(folds: np.ndarray, patches: ValueNoise, points: np.ndarray) -> np.ndarray:
    """Folds modulated by smooth noise so that they appear in patches, not uniform stripes."""
    p = smoothstep(0.5 + 0.5 * patches(points) / patches.amp, 0.3, 0.8)
    return folds * (FOLD_PATCH_FLOOR + (1.0 - FOLD_PATCH_FLOOR) * p)


def joint_envelope(t: np.ndarray, centre: float, width: float) -> np.ndarray:
    return FOLD_BASELINE + (1.0 - FOLD_BASELINE) * np.exp(-(((t - centre) / width) ** 2))


def lip_profile(distance: np.ndarray) -> np.ndarray:
    """A rolled hem's cross-section: distance (m) from the hem line -> bump in [0, 1]."""
    return np.exp(-((distance / HEM_LIP_WIDTH) ** 2))


def bounded(sdf, centre: np.ndarray, radius: float, x: np.ndarray) -> np.ndarray:
    """Evaluate sdf only near its bounding sphere (centre, radius); FAR_DISTANCE elsewhere."""
    out = np.full(len(x), FAR_DISTANCE)
    near = np.flatnonzero(np.linalg.norm(x - centre, axis=1) < radius + VOLUME_MARGIN)
    out[near] = sdf(x[near])
    return out


def coverage_mask(blended: np.ndarray) -> np.ndarray:
    return smoothstep(blended, COVERAGE_THRESHOLD - COVERAGE_SOFTNESS / 2, COVERAGE_THRESHOLD + COVERAGE_SOFTNESS / 2)


def masked_offset(mask: np.ndarray, q: Query, thickness_at, floor: float) -> np.ndarray:
    """``mask * max(thickness_at(q), floor)``, with the (costly) thickness evaluated only where the
    coverage mask (N,) is nonzero: elsewhere the product is exactly 0 anyway."""
    out = np.zeros(len(mask))
    sel = np.flatnonzero(mask > 0)
    if len(sel):
        out[sel] = mask[sel] * np.maximum(thickness_at(q.subset(sel)), floor)
    return out


@dataclasses.dataclass
class Top:
    """A top: torso between hem and neckline, sleeves to a length (NO_SLEEVE: none).

    Families: tight long-sleeve top, t-shirt, jacket, hoodie (its hood is a ``Hood`` volume),
    tank top (no sleeves, armholes, scoop neck), the bodice of a dress and the upper part of a
    long coat (their skirts are ``Tube`` shells).
    """

    label: str
    sleeve: float  # along the arm chain, 0 shoulder .. 1 wrist
    hem_z: float  # absolute height of the bottom hem
    neck_z: float  # absolute height of the neckline on the torso/neck
    thickness: float
    looseness: float
    flare: float  # extra looseness toward the hem (m)
    lip: float  # rolled hem height (m)
    folds_limb: FoldBank
    folds_torso: FoldBank
    folds_waist: FoldBank
    noise: ValueNoise
    patches: ValueNoise
    fold_envelope: float  # elbow fold concentration width (in chain units)
    armhole: float = 0.0  # radius (m) of the bare armholes around the shoulders; 0: none
    scoop: float = 0.0  # depth (m) the neckline drops at the front centre; 0: none

    @staticmethod
    def draw(rng: np.random.Generator, frame: BodyFrame, label: str) -> Top:
        hips_z = frame.joints["Hips"][2]
        neck_z = frame.joints["Neck"][2]
        if label == "tight-top":
            sleeve, thick, loose, flare = (rng.uniform(0.85, 1.0), rng.uniform(2, 3.5) * MM, rng.uniform(0.5, 3) * MM,
                                           rng.uniform(0, 4) * MM)
            hem = hips_z - rng.uniform(0.0, 0.08)
            relief = rng.uniform(1.0, 2.5) * MM
        elif label == "t-shirt":
            sleeve, thick, loose, flare = (rng.uniform(0.18, 0.42), rng.uniform(2.5, 4) * MM, rng.uniform(4, 14) * MM,
                                           rng.uniform(4, 15) * MM)
            hem = hips_z - rng.uniform(0.02, 0.14)
            relief = rng.uniform(2.0, 4.5) * MM
        elif label == "jacket":  # thick, long sleeves, longer hem, higher collar
            sleeve, thick, loose, flare = (rng.uniform(0.93, 1.04), rng.uniform(8, 16) * MM, rng.uniform(8, 22) * MM,
                                           rng.uniform(5, 20) * MM)
            hem = hips_z - rng.uniform(0.08, 0.22)
            relief = rng.uniform(3.0, 5.0) * MM
        elif label == "hoodie":  # thick and baggy, long sleeves; the hood lies around the neck
            sleeve, thick, loose, flare = (rng.uniform(0.93, 1.02), rng.uniform(7, 13) * MM, rng.uniform(12, 24) * MM,
                                           rng.uniform(3, 12) * MM)
            hem = hips_z - rng.uniform(0.04, 0.14)
            relief = rng.uniform(3.5, 5.5) * MM
        elif label == "tank-top":  # thin, bare arms and shoulders
            sleeve, thick, loose, flare = NO_SLEEVE, rng.uniform(2, 3.5) * MM, rng.uniform(1, 8) * MM, rng.uniform(2, 12) * MM
            hem = hips_z - rng.uniform(-0.02, 0.1)
            relief = rng.uniform(1.0, 3.0) * MM
        elif label == "dress":  # the bodice; the hem hides inside the dress's skirt shell
            sleeveless = rng.random() < DRESS_SLEEVELESS
            sleeve = NO_SLEEVE if sleeveless else rng.uniform(0.12, 0.35)
            thick, loose, flare = rng.uniform(2.5, 4) * MM, rng.uniform(2, 8) * MM, 0.0
            hem = hips_z - 0.06
            relief = rng.uniform(1.5, 3.5) * MM
        elif label == "long-coat":  # the upper part; the coat's skirt is a shell from the hips down
            sleeve, thick, loose, flare = (rng.uniform(0.95, 1.04), rng.uniform(10, 16) * MM, rng.uniform(10, 20) * MM,
                                           rng.uniform(0, 8) * MM)
            hem = hips_z - rng.uniform(0.0, 0.06)
            relief = rng.uniform(3.0, 5.0) * MM
        else:
            raise ValueError(f"not a top: {label}")
        collar = rng.uniform(0.0, 0.03) if label not in ("jacket", "long-coat") else rng.uniform(0.03, 0.07)
        top = Top(
            label=label, sleeve=sleeve, hem_z=hem, neck_z=neck_z - 0.03 + collar, thickness=thick, looseness=loose,
            flare=flare, lip=rng.uniform(0.8, 2.0) * MM,
            folds_limb=FoldBank.draw(rng, 5, relief, (0.02, 0.06)),
            folds_torso=FoldBank.draw(rng, 5, relief * 0.8, (0.04, 0.12)),
            folds_waist=FoldBank.draw(rng, 4, relief * 0.8, (0.02, 0.05)),
            noise=ValueNoise.draw(rng, cell=rng.uniform(0.06, 0.12), amp=rng.uniform(0.5, 1.5) * MM),
            patches=ValueNoise.draw(rng, cell=rng.uniform(0.1, 0.2), amp=1.0),
            fold_envelope=rng.uniform(0.1, 0.2),
        )
        if top.sleeve == NO_SLEEVE:
            top.armhole = rng.uniform(0.075, 0.1)
        if label in ("tank-top", "dress"):
            top.scoop = rng.uniform(0.03, 0.12)
        return top

    def offset(self, frame: BodyFrame, q: Query) -> np.ndarray:
        return masked_offset(coverage_mask(self._coverage(frame, q)), q, lambda qs: self._thickness(frame, qs), self.thickness)

    def _coverage(self, frame: BodyFrame, q: Query) -> np.ndarray:
        z = q.points[:, 2]
        # The body's trunk includes the tops of the thighs: a long top covers them down to its hem.
        trunk = q.group(frame, "torso") + q.group(frame, "leg.L") + q.group(frame, "leg.R")
        neck_z = self.neck_z - self._scoop(frame, q.points) if self.scoop > 0 else self.neck_z
        torso = trunk * below(-z, -self.hem_z) * below(z, neck_z)
        if self.armhole > 0:
            torso = torso * self._outside_armholes(frame, q.points)
        neck = q.group(frame, "head") * below(z, neck_z)
        cov = torso + neck
        for side in SIDES:
            t = q.limb_t[(side, "arm")]
            g = q.group(frame, f"arm.{side}") + q.group(frame, f"hand.{side}")
            cov = cov + g * below(t, self.sleeve)
        return cov

    def _thickness(self, frame: BodyFrame, q: Query) -> np.ndarray:
        z = q.points[:, 2]
        trunk = q.group(frame, "torso") + q.group(frame, "leg.L") + q.group(frame, "leg.R")
        folds = trunk * self._torso_folds(frame, q)
        loose = self.looseness + self.flare * smoothstep(-z, -(self.hem_z + 0.25), -self.hem_z)
        loose_map = np.full(len(z), 1.0) * loose
        for side in SIDES:
            t = q.limb_t[(side, "arm")]
            g = q.group(frame, f"arm.{side}") + q.group(frame, f"hand.{side}")
            env = joint_envelope(t, 0.5, self.fold_envelope)  # compression folds at the elbow
            folds = folds + g * env * self.folds_limb.rings(t * q.limb_length[(side, "arm")], q.limb_angle[(side, "arm")])
            # Sleeves are looser toward their end for short sleeves.
            loose_map = loose_map + g * (self.flare * 0.5) * smoothstep(t, 0.0, max(self.sleeve, 1e-3))
        hem_lip = self.lip * self._near_hem(frame, q, trunk)
        return self.thickness + loose_map + patchy(folds, self.patches, q.points) + self.noise(q.points) + hem_lip

    def _armhole_distances(self, frame: BodyFrame, p: np.ndarray) -> list[np.ndarray]:
        centres = [frame.joints[f"{_SIDE_PREFIX[s]}Arm"] + np.array([0.0, 0.0, -ARMHOLE_DROP]) for s in SIDES]
        return [np.linalg.norm(p - c, axis=1) for c in centres]

    def _outside_armholes(self, frame: BodyFrame, p: np.ndarray) -> np.ndarray:
        """0 inside the armholes (spheres around the shoulders), 1 elsewhere, with a hem-like edge."""
        out = np.ones(len(p))
        for d in self._armhole_distances(frame, p):
            out = out * (1.0 - below(d, self.armhole))
        return out

    def _scoop(self, frame: BodyFrame, p: np.ndarray) -> np.ndarray:
        """How far (m) the neckline drops at p: a U deepest at the front centre, zero at the back."""
        neck = frame.joints["Neck"]
        front = smoothstep(neck[1] - p[:, 1], 0.0, SCOOP_FRONT_DEPTH)
        across = np.sqrt(np.clip(1.0 - ((p[:, 0] - neck[0]) / SCOOP_HALF_WIDTH) ** 2, 0.0, 1.0))
        return self.scoop * front * across

    def _torso_folds(self, frame: BodyFrame, q: Query) -> np.ndarray:
        """Drapes radiating under the arms, and compression folds around the waist above the hem."""
        p = q.points
        armpits = [frame.joints[f"{_SIDE_PREFIX[s]}Arm"] + np.array([0.0, 0.0, -0.06]) for s in SIDES]
        near_armpit = sum(np.exp(-((np.linalg.norm(p - a, axis=1) / 0.12) ** 2)) for a in armpits)
        drapes = self.folds_torso.planes(p) * (FOLD_BASELINE + near_armpit)
        spine = frame.joints["Spine"]
        around = np.arctan2(p[:, 1] - spine[1], p[:, 0] - spine[0])
        waist = np.exp(-(((p[:, 2] - self.hem_z - 0.06) / 0.07) ** 2))
        return drapes + waist * self.folds_waist.rings(p[:, 2], around)

    def _near_hem(self, frame: BodyFrame, q: Query, trunk: np.ndarray) -> np.ndarray:
        z = q.points[:, 2]
        lip = trunk * lip_profile(z - self.hem_z)
        for side in SIDES:
            g = q.group(frame, f"arm.{side}")
            length = q.limb_length[(side, "arm")]
            lip = lip + g * lip_profile((q.limb_t[(side, "arm")] - self.sleeve) * length)
        if self.armhole > 0:  # a bound edge around the armholes
            for d in self._armhole_distances(frame, q.points):
                lip = lip + trunk * lip_profile(d - self.armhole)
        return lip


@dataclasses.dataclass
class Bottom:
    """Shorts, trousers or wide trousers: the pelvis below the waistband and the legs down to a length.

    Shorts drawn ``under`` a skirt or dress are short and tight. Wide trousers flare to several
    centimetres at the hem and hang in vertical folds (``drape_*``; 0 for the other families).
    """

    label: str
    length: float  # along the leg chain, 0 hip .. 1 ankle
    waist_z: float
    thickness: float
    looseness: float
    flare: float
    lip: float
    folds: FoldBank
    noise: ValueNoise
    patches: ValueNoise
    fold_envelope: float
    flare_start: float = 0.3  # along the leg chain, where the flare begins
    drape_count: int = 0  # vertical folds around each leg
    drape_amp: float = 0.0  # their half-amplitude (m)
    drape_phase: float = 0.0
    drape_twist: float = 0.0  # radians the folds turn from hip to ankle

    @staticmethod
    def draw(rng: np.random.Generator, frame: BodyFrame, label: str, under: bool = False) -> Bottom:
        hips_z = frame.joints["Hips"][2]
        if label == "shorts" and under:
            length, loose, flare = rng.uniform(0.1, 0.2), rng.uniform(1, 4) * MM, rng.uniform(0, 3) * MM
            relief = rng.uniform(0.8, 2.0) * MM
        elif label == "shorts":
            length, loose, flare = rng.uniform(0.2, 0.48), rng.uniform(4, 15) * MM, rng.uniform(3, 15) * MM
            relief = rng.uniform(1.5, 3.5) * MM
        elif label == "trousers":
            length, loose, flare = rng.uniform(0.93, 1.03), rng.uniform(3, 12) * MM, rng.uniform(0, 14) * MM
            relief = rng.uniform(2.0, 4.5) * MM
        elif label == "wide-trousers":
            length, loose, flare = rng.uniform(0.97, 1.04), rng.uniform(8, 14) * MM, rng.uniform(22, 36) * MM
            relief = rng.uniform(2.0, 4.0) * MM
        else:
            raise ValueError(f"not a bottom: {label}")
        bottom = Bottom(
            label=label, length=length, waist_z=hips_z + rng.uniform(0.03, 0.12), thickness=rng.uniform(2.5, 5) * MM,
            looseness=loose, flare=flare, lip=rng.uniform(1.0, 2.5) * MM,
            folds=FoldBank.draw(rng, 5, relief, (0.025, 0.07)),
            noise=ValueNoise.draw(rng, cell=rng.uniform(0.06, 0.12), amp=rng.uniform(0.5, 1.5) * MM),
            patches=ValueNoise.draw(rng, cell=rng.uniform(0.1, 0.2), amp=1.0),
            fold_envelope=rng.uniform(0.1, 0.2),
        )
        if label == "wide-trousers":
            bottom.flare_start = rng.uniform(0.1, 0.25)
            bottom.drape_count = int(rng.integers(5, 10))
            bottom.drape_amp = rng.uniform(3, 6) * MM
            bottom.drape_phase = rng.uniform(0, 2 * np.pi)
            bottom.drape_twist = rng.uniform(-0.6, 0.6)
        return bottom

    def offset(self, frame: BodyFrame, q: Query) -> np.ndarray:
        return masked_offset(coverage_mask(self._coverage(frame, q)), q, lambda qs: self._thickness(frame, qs), self.thickness)

    def _coverage(self, frame: BodyFrame, q: Query) -> np.ndarray:
        z = q.points[:, 2]
        cov = q.group(frame, "torso") * below(z, self.waist_z)
        for side in SIDES:
            g = q.group(frame, f"leg.{side}") + q.group(frame, f"foot.{side}")
            cov = cov + g * below(q.limb_t[(side, "leg")], self.length)
        return cov

    def _thickness(self, frame: BodyFrame, q: Query) -> np.ndarray:
        z = q.points[:, 2]
        folds = np.zeros(len(z))
        loose = np.full(len(z), self.looseness)
        lip = q.group(frame, "torso") * lip_profile(z - self.waist_z)
        for side in SIDES:
            t = q.limb_t[(side, "leg")]
            length = q.limb_length[(side, "leg")]
            g = q.group(frame, f"leg.{side}") + q.group(frame, f"foot.{side}")
            env = joint_envelope(t, 0.5, self.fold_envelope) + 0.6 * smoothstep(t, 0.75, 1.0)  # knee folds, ankle pooling
            folds = folds + g * env * self.folds.rings(t * length, q.limb_angle[(side, "leg")])
            loose = loose + g * self.flare * smoothstep(t, self.flare_start, max(self.length, self.flare_start + 0.01))
            lip = lip + g * lip_profile((t - self.length) * length)
            if self.drape_count:  # vertical folds, growing from the thigh toward the hem
                angle = q.limb_angle[(side, "leg")]
                folds = folds + g * smoothstep(t, 0.1, 0.6) * self.drape_amp * np.sin(
                    self.drape_count * angle + self.drape_phase + self.drape_twist * t)
        return self.thickness + loose + patchy(folds, self.patches, q.points) + self.noise(q.points) + self.lip * lip


@dataclasses.dataclass
class Shoes:
    """Shoes: an offset on the feet up to the ankle; the shoe bodies are ``ShoeVolume``s."""

    top: float  # along the leg chain; 1 is the ankle joint
    thickness: float
    label: str = "shoes"

    @staticmethod
    def draw(rng: np.random.Generator, frame: BodyFrame) -> Shoes:
        return Shoes(top=rng.uniform(0.95, 1.04), thickness=rng.uniform(5, 10) * MM)

    def offset(self, frame: BodyFrame, q: Query) -> np.ndarray:
        cov = np.zeros(len(q.points))
        for side in SIDES:
            t = q.limb_t[(side, "leg")]
            cov = cov + (q.group(frame, f"foot.{side}") + q.group(frame, f"leg.{side}")) * (1.0 - below(t, self.top))
        return coverage_mask(cov) * self.thickness


@dataclasses.dataclass
class ShoeVolume:
    """One shoe's body: a rounded box from heel to toe with a flat, thick sole."""

    centre: np.ndarray
    axes: np.ndarray  # (3, 3) rows: along the foot, across, up
    half: np.ndarray  # (3,) half extents before rounding
    rounding: float
    label: str = "shoes"
    loose: ClassVar[bool] = False  # follows the feet: carried weights are right

    @staticmethod
    def draw(rng: np.random.Generator, frame: BodyFrame, side: str) -> ShoeVolume:
        p = _SIDE_PREFIX[side]
        gi = frame.group_index
        foot = frame.vertices[frame.groups[:, gi[f"foot.{side}"]] > 0.5]
        ankle, toe = frame.joints[f"{p}Foot"], frame.tails[f"{p}ToeBase"]
        along = toe - ankle
        along[2] = 0.0
        along /= np.linalg.norm(along)
        up = np.array([0.0, 0.0, 1.0])
        across = np.cross(up, along)
        axes = np.stack([along, across, up])
        local = (foot - ankle) @ axes.T
        sole = rng.uniform(8, 22) * MM
        margin = rng.uniform(6, 12) * MM
        lo = local.min(0) - np.array([margin, margin, sole])
        hi = local.max(0) + np.array([margin * 1.5, margin, 0.0])
        hi[2] = lo[2] + (hi[2] - lo[2]) * rng.uniform(0.45, 0.6)  # the shoe rises to about the ankle's height
        rounding = rng.uniform(0.025, 0.04)
        centre = ankle + 0.5 * (lo + hi) @ axes
        return ShoeVolume(centre=centre, axes=axes, half=0.5 * (hi - lo) - rounding, rounding=rounding)

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        return bounded(self._sdf, self.centre, float(np.linalg.norm(self.half)) + self.rounding, x)

    def _sdf(self, x: np.ndarray) -> np.ndarray:
        q = np.abs((x - self.centre) @ self.axes.T) - self.half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(q.max(1), 0.0)
        return outside + inside - self.rounding


@dataclasses.dataclass
class HairCap:
    """Short hair: an offset cap on the head above a hairline that is higher at the forehead.

    Under long hair it reaches lower at the back; hair ``tied`` back (a ponytail) is thin, combed
    flat and covers the back of the head down to the nape.
    """

    front_cos: float  # coverage where the direction from the head centre has z above this (front)
    back_cos: float  # ... at the back
    thickness: float
    strands: FoldBank
    noise: ValueNoise
    label: str = "hair-short"

    @staticmethod
    def draw(rng: np.random.Generator, frame: BodyFrame, long: bool = False, tied: bool = False) -> HairCap:
        if tied:  # part of the ponytail hairstyle, and labelled so
            return HairCap(
                front_cos=rng.uniform(0.45, 0.65), back_cos=rng.uniform(-0.6, -0.4), thickness=rng.uniform(3, 7) * MM,
                strands=FoldBank.draw(rng, 4, rng.uniform(0.6, 1.2) * MM, (0.004, 0.01)),
                noise=ValueNoise.draw(rng, cell=rng.uniform(0.03, 0.06), amp=rng.uniform(0.5, 1.2) * MM),
                label="hair-ponytail",
            )
        return HairCap(
            front_cos=rng.uniform(0.45, 0.65),
            back_cos=rng.uniform(-0.45, 0.0) if long else rng.uniform(-0.3, 0.15),
            thickness=rng.uniform(6, 18) * MM,
            strands=FoldBank.draw(rng, 4, rng.uniform(0.8, 2.0) * MM, (0.004, 0.012)),
            noise=ValueNoise.draw(rng, cell=rng.uniform(0.03, 0.06), amp=rng.uniform(1.0, 3.0) * MM),
        )

    def max_thickness(self) -> float:
        """An upper bound of the offset (m): what a hat over this hair must exceed."""
        return self.thickness + float(self.strands.amp.sum()) + self.noise.amp

    def centre(self, frame: BodyFrame) -> np.ndarray:
        return 0.5 * (frame.joints["Head"] + frame.tails["Head"])

    def offset(self, frame: BodyFrame, q: Query) -> np.ndarray:
        u, limit = self._hairline(frame, q.points)
        cov = q.group(frame, "head") * (1.0 - below(u[:, 2], limit, 0.04))
        return masked_offset(coverage_mask(cov), q, self._thickness_at(frame), 1 * MM)

    def _hairline(self, frame: BodyFrame, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit directions (N, 3) from the head centre and the hairline there (N,), in cosine units."""
        d = p - self.centre(frame)
        u = d / (np.linalg.norm(d, axis=1, keepdims=True) + 1e-12)
        # Front is -Y: interpolate the hairline between the back and the front by u_y.
        return u, self.back_cos + (self.front_cos - self.back_cos) * smoothstep(-u[:, 1], -0.2, 0.6)

    def _thickness_at(self, frame: BodyFrame):
        def thickness(q: Query) -> np.ndarray:
            u, limit = self._hairline(frame, q.points)
            d = q.points - self.centre(frame)
            azimuth = np.arctan2(d[:, 1], d[:, 0])
            strands = self.strands.rings(azimuth * 0.1, np.zeros(len(d)))  # fine ridges running top to bottom
            return self.thickness * smoothstep(u[:, 2], limit - 0.05, limit + 0.25) + strands + self.noise(q.points)

        return thickness


@dataclasses.dataclass
class HatDome:
    """The crown of a hat over the hair: a baseball cap (panel seams; its peak is a ``Brim``) or a
    knitted beanie (vertical ribs, a turned-up cuff)."""

    style: str  # "cap" or "beanie"
    front_cos: float  # the lower edge, as HairCap's hairline
    back_cos: float
    thickness: float  # above the hair's thickest point
    ribs: int  # seams (cap) or knit ribs (beanie) around the head
    rib_amp: float
    cuff: float  # beanie: extra thickness of the cuff band (m); cap: 0
    cuff_height: float  # the band's height in the same cosine units as the edge
    noise: ValueNoise
    label: str = "hat"

    @staticmethod
    def draw(rng: np.random.Generator, frame: BodyFrame, hair: HairCap, style: str) -> HatDome:
        base = hair.max_thickness()
        if style == "cap":
            return HatDome(style=style, front_cos=rng.uniform(0.3, 0.42), back_cos=rng.uniform(-0.1, 0.1),
                           thickness=base + rng.uniform(2, 5) * MM, ribs=6, rib_amp=rng.uniform(0.8, 1.5) * MM, cuff=0.0,
                           cuff_height=0.0, noise=ValueNoise.draw(rng, cell=0.05, amp=rng.uniform(0.3, 0.8) * MM))
        return HatDome(style=style, front_cos=rng.uniform(0.2, 0.38), back_cos=rng.uniform(-0.35, -0.1),
                       thickness=base + rng.uniform(4, 9) * MM, ribs=int(rng.integers(40, 70)),
                       rib_amp=rng.uniform(0.6, 1.2) * MM,
                       cuff=rng.uniform(3, 7) * MM, cuff_height=rng.uniform(0.15, 0.25),
                       noise=ValueNoise.draw(rng, cell=rng.uniform(0.03, 0.06), amp=rng.uniform(0.5, 1.5) * MM))

    def centre(self, frame: BodyFrame) -> np.ndarray:
        return 0.5 * (frame.joints["Head"] + frame.tails["Head"])

    def edge(self, u: np.ndarray) -> np.ndarray:
        """The lower edge in cosine units at unit directions u (N, 3) from the head centre."""
        return self.back_cos + (self.front_cos - self.back_cos) * smoothstep(-u[:, 1], -0.2, 0.6)

    def offset(self, frame: BodyFrame, q: Query) -> np.ndarray:
        d = q.points - self.centre(frame)
        u = d / (np.linalg.norm(d, axis=1, keepdims=True) + 1e-12)
        cov = q.group(frame, "head") * (1.0 - below(u[:, 2], self.edge(u), HAT_EDGE_WIDTH))
        return masked_offset(coverage_mask(cov), q, lambda qs: self._thickness(frame, qs), self.thickness * 0.5)

    def _thickness(self, frame: BodyFrame, q: Query) -> np.ndarray:
        d = q.points - self.centre(frame)
        u = d / (np.linalg.norm(d, axis=1, keepdims=True) + 1e-12)
        limit = self.edge(u)
        azimuth = np.arctan2(d[:, 1], d[:, 0])
        if self.style == "cap":  # seams: shallow grooves between the panels
            relief = -self.rib_amp * np.cos(self.ribs * azimuth * 0.5) ** 8
        else:
            relief = self.rib_amp * np.sin(self.ribs * azimuth)
            relief = relief + self.cuff * below(u[:, 2], limit + self.cuff_height, HAT_EDGE_WIDTH)  # the turned-up band
        return self.thickness + relief + self.noise(q.points)


# --------------------------------------------------------------------------------------
# Free volumes (unioned with the offset surface)
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class LongHair:
    """A soft volume of hair hanging behind the head and neck, with strand-like ridges."""

    top: np.ndarray
    bottom: np.ndarray
    r_top: float
    r_bottom: float
    flatten: float  # the volume is thinner front-to-back by this factor
    strands: FoldBank
    face_y: float  # the hair stays behind this plane (y larger is further back), off the face
    label: str = "hair-long"
    loose: ClassVar[bool] = True  # hangs off the body: its weights get the loose garments' extra smoothing

    @staticmethod
    def draw(rng: np.random.Generator, frame: BodyFrame) -> LongHair:
        head = 0.5 * (frame.joints["Head"] + frame.tails["Head"])
        radius = 0.5 * np.linalg.norm(frame.tails["Head"] - frame.joints["Head"])
        top = head + np.array([0.0, rng.uniform(0.02, 0.035), -0.01])
        drop = rng.uniform(0.15, 0.4)
        bottom = top + np.array([0.0, rng.uniform(0.04, 0.08), -drop])
        return LongHair(top=top, bottom=bottom, r_top=radius * rng.uniform(0.85, 1.0), r_bottom=radius * rng.uniform(0.45, 0.85),
                        flatten=rng.uniform(1.3, 1.8), strands=FoldBank.draw(rng, 4, rng.uniform(1.0, 2.5) * MM, (0.006, 0.02)),
                        face_y=float(head[1] - rng.uniform(0.0, 0.02)))

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        """Approximate signed distance (negative inside) of a tapered, flattened capsule. x: (N, 3)."""
        centre = 0.5 * (self.top + self.bottom)
        radius = 0.5 * float(np.linalg.norm(self.bottom - self.top)) + max(self.r_top, self.r_bottom)
        return bounded(self._sdf, centre, radius, x)

    def _sdf(self, x: np.ndarray) -> np.ndarray:
        axis = self.bottom - self.top
        length = np.linalg.norm(axis)
        axis = axis / length
        y_scale = np.array([1.0, self.flatten, 1.0])
        rel = x - self.top
        s = np.clip(rel @ axis, 0.0, length)
        radial = (rel - s[:, None] * axis) * y_scale
        r = self.r_top + (self.r_bottom - self.r_top) * (s / length)
        d = np.linalg.norm(radial, axis=1) - r
        azimuth = np.arctan2(rel[:, 1], rel[:, 0])
        d = d / self.flatten ** 0.5 - self.strands.rings(azimuth * 0.1, np.zeros(len(x)))
        return np.maximum(d, self.face_y - x[:, 1])
