"""Loose shells: skirts, the skirt of a dress and the lower part of a long coat.

A shell is a flared elliptic tube from a waist height down to a hem. It is not an offset of the
legs: cloth hangs from the hips and does not follow each leg. Two things keep it from posing as a
rigid box:

* It is **designed in the rest pose** (legs hanging), where a skirt hangs as it does on a person,
  and carried into the canonical pose (legs spread) through the same skinning weights that pose
  it later. A pose near rest shows the designed skirt; the legs-spread canonical pose never
  shapes it.
* Its **weights** (``LegBlend``) go from the pelvis at the waist into the thighs toward the hem,
  blended across the body by lateral position: the left half follows the left thigh, the right
  half the right thigh, the middle both. The lateral blend is chosen so that a horizontal line
  across the canonical legs maps to the rest pose by an affine function of its x: the shell never
  folds over itself when carried there, and a striding pose swings it smoothly.

The shell is a field like the other volumes (negative inside), so it is unioned with the body
and the offset garments; it contains the rest-pose body and every garment under it (their
surface points are what ``Tube.fit`` wraps).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from gdna_cli.data.garments import FAR_DISTANCE, MM, VOLUME_MARGIN, BodyFrame, bounded, smoothstep

# Bones a loose shell is skinned to, in the order of ``LegBlend.weights``' columns.
LEG_BONES = ("Hips", "LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg")
# Below the hip joints by this much (m), about the crotch, a shell follows the legs only.
LEG_FULL_BELOW_HIP = 0.06
# Below the knees a share of the thighs' weight moves to the shins over this height (m).
KNEE_RAMP = 0.15
# Tube profiles are tabulated every this much (m) from the waist to the hem ...
TUBE_LEVEL_STEP = 0.01
# ... from the surface points within this height (m) of each level.
TUBE_BAND = 0.012
# Moving-average half-windows (levels) for the tube's centre line and for its radius profile.
TUBE_CENTRE_SMOOTH = 6
TUBE_PROFILE_SMOOTH = 3
# The top rim lies this far (m) inside the surface it starts from, so it never shows.
TUBE_TOP_INSET = 3 * MM
# Smallest half-axis of a tube (m), for empty or degenerate bands.
TUBE_MIN_HALF = 0.03
# Points per level when a tube is sampled for an outer shell to contain it.
TUBE_SAMPLE_ANGLES = 48


def _apply(transform: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A rigid (4, 4) transform applied to points (N, 3)."""
    return np.stack([_apply_row(transform[i], x) for i in range(3)], 1)


def _apply_row(row: np.ndarray, x: np.ndarray) -> np.ndarray:
    """One row (4,) of a transform applied to points (N, 3): that coordinate of the result (N,)."""
    return x[:, 0] * row[0] + x[:, 1] * row[1] + x[:, 2] * row[2] + row[3]


def _moving_average(values: np.ndarray, half: int) -> np.ndarray:
    """Moving average along axis 0 with edge padding; values (K, C)."""
    if half <= 0 or len(values) < 2:
        return values.copy()
    padded = np.concatenate([np.repeat(values[:1], half, 0), values, np.repeat(values[-1:], half, 0)])
    kernel = np.ones(2 * half + 1) / (2 * half + 1)
    return np.stack([np.convolve(padded[:, c], kernel, mode="valid") for c in range(values.shape[1])], 1)


def upper_concave_envelope(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The smallest concave function above the points (x ascending (K,), y (K,)), at x.

    For a skirt's radius against depth below the waist this is cloth stretched from the widest
    part of the hips straight to the hem.
    """
    hull: list[int] = []
    for i in range(len(x)):
        while len(hull) >= 2:
            o, a = hull[-2], hull[-1]
            cross = (x[a] - x[o]) * (y[i] - y[o]) - (y[a] - y[o]) * (x[i] - x[o])
            if cross < 0:  # a right turn: hull[-1] stays on the upper hull
                break
            hull.pop()
        hull.append(i)
    return np.interp(x, x[hull], y[hull])


@dataclasses.dataclass
class LegBlend:
    """Skinning weights of a loose shell at canonical points, and the rest-pose map they imply.

    Weights over LEG_BONES: the pelvis keeps ``1 - sigma``, the legs share ``sigma`` (0 at top_z,
    1 at full_z and below), split left/right by ``lam``; below the knees ``kappa`` of a leg's
    share moves from the thigh to the shin (it does not change the rest map: the canonical pose
    rotates only the thighs).
    """

    top_z: float
    full_z: float
    hip_z: float  # canonical height of the hip joints
    knee_z: float
    knee_share: float
    axis_z: np.ndarray  # (K,) ascending canonical heights of the leg axes
    axis_x: np.ndarray  # (2, K) lateral position of the left and right leg axes there
    to_rest: np.ndarray  # (3, 4, 4) canonical -> rest of the pelvis, the left thigh and the right thigh

    @staticmethod
    def from_frame(frame: BodyFrame, top_z: float, knee_share: float) -> LegBlend:
        j = frame.joints
        zs, xs = [], []
        for p in ("Left", "Right"):
            hip, knee, ankle = j[f"{p}UpLeg"], j[f"{p}Leg"], j[f"{p}Foot"]
            zs.append([ankle[2] - 1.0, ankle[2], knee[2], hip[2], hip[2] + 1.0])
            xs.append([ankle[0], ankle[0], knee[0], hip[0], hip[0]])
        if not np.allclose(zs[0], zs[1], atol=1e-3):
            raise ValueError("the canonical legs are not symmetric in height")
        index = {n: i for i, n in enumerate(frame.bone_names)}
        hip_z = 0.5 * (j["LeftUpLeg"][2] + j["RightUpLeg"][2])
        return LegBlend(
            top_z=float(top_z), full_z=float(min(hip_z - LEG_FULL_BELOW_HIP, top_z - 0.02)), hip_z=float(hip_z),
            knee_z=float(0.5 * (j["LeftLeg"][2] + j["RightLeg"][2])), knee_share=float(knee_share),
            axis_z=np.asarray(zs[0], np.float64), axis_x=np.asarray(xs, np.float64),
            to_rest=frame.to_rest[[index["Hips"], index["LeftUpLeg"], index["RightUpLeg"]]],
        )

    def lateral(self, x: np.ndarray) -> np.ndarray:
        """The left leg's share lam (N,) in [0, 1] at canonical points x (N, 3).

        Between the two leg axes, lam makes the rest-pose x of the blended thigh motion an affine
        function of the canonical x (from the right axis's rest x to the left one's), so that
        horizontal lines neither fold nor bunch; beyond an axis, that leg alone.
        """
        z = x[:, 2]
        xl, xr = np.interp(z, self.axis_z, self.axis_x[0]), np.interp(z, self.axis_z, self.axis_x[1])
        row_l, row_r = self.to_rest[1, 0], self.to_rest[2, 0]  # the x rows of the thighs' motions
        ax, bx = _apply_row(row_l, x), _apply_row(row_r, x)
        # The same rows at the leg axes (only the x coordinate differs from x's).
        al, br = ax + (xl - x[:, 0]) * row_l[0], bx + (xr - x[:, 0]) * row_r[0]
        target = br + (x[:, 0] - xr) / (xl - xr) * (al - br)
        den = ax - bx
        safe = np.abs(den) > 1e-9
        lam = np.full(len(x), 0.5)
        lam[safe] = (target[safe] - bx[safe]) / den[safe]
        lam = np.clip(lam, 0.0, 1.0)
        lam[x[:, 0] >= xl] = 1.0
        lam[x[:, 0] <= xr] = 0.0
        return lam

    def shares(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """sigma (legs' share), lam (left's share of it) and kappa (shins' share of that), each (N,)."""
        z = x[:, 2]
        sigma = smoothstep(-z, -self.top_z, -self.full_z)
        kappa = self.knee_share * smoothstep(-z, -self.knee_z, -(self.knee_z - KNEE_RAMP))
        return sigma, self.lateral(x), kappa

    def weights(self, x: np.ndarray) -> np.ndarray:
        """Weights (N, 5) over LEG_BONES at canonical points x (N, 3); rows sum to 1."""
        sigma, lam, kappa = self.shares(x)
        left, right = sigma * lam, sigma * (1.0 - lam)
        return np.stack([1.0 - sigma, left * (1 - kappa), left * kappa, right * (1 - kappa), right * kappa], 1)

    def to_rest_points(self, x: np.ndarray) -> np.ndarray:
        """Where LBS with these weights carries canonical points x (N, 3) in the rest pose (N, 3)."""
        sigma, lam, _ = self.shares(x)
        legs = lam[:, None] * _apply(self.to_rest[1], x) + (1.0 - lam[:, None]) * _apply(self.to_rest[2], x)
        return (1.0 - sigma[:, None]) * _apply(self.to_rest[0], x) + sigma[:, None] * legs

    def rest_depth_factor(self) -> float:
        """An upper bound of (canonical depth below the hips) / (rest depth): 1 / cos of the thighs' turn."""
        rot = self.to_rest[1, :3, :3]
        cos = np.clip((np.trace(rot) - 1.0) / 2.0, 0.1, 1.0)
        return float(1.0 / cos)


@dataclasses.dataclass
class Tube:
    """A loose shell: an elliptic tube from top_z to hem_z in the rest pose, flared toward the hem.

    The profile (centre and half-axes at each level) is fitted by ``fit`` to the rest-pose
    surface it must contain; pleats push the wall outward only, so the fit still holds.
    """

    label: str
    top_z: float  # the waist; the pelvis does not move between rest and canonical
    hem_z: float  # in the rest pose
    thickness: float
    clearance: float  # at least this gap (m) between the inner wall and what the tube contains
    flare: float  # extra radius (m) at the hem
    pleats: int
    pleat_amp: float  # fraction of the radius, reached at the hem
    pleat_phase: float
    blend: LegBlend
    depths: np.ndarray | None = None  # (K,) ascending, 0 at top_z
    centres: np.ndarray | None = None  # (K, 2) x, y
    radii: np.ndarray | None = None  # (K, 2) half-axes at the wall's middle
    d_centres: np.ndarray | None = None  # (K, 2) derivatives along depth
    d_radii: np.ndarray | None = None
    z_low: float = -np.inf  # no canonical point below this maps into the tube
    # Filled from the wall inward (the legs inside it), as a scan reconstructs a skirt when no camera sees under
    # it; False: a cloth wall of ``thickness`` with the legs in air inside.
    solid: bool = False
    loose: ClassVar[bool] = True
    skin_ignores_carried: ClassVar[bool] = True
    analytic_skin: ClassVar[bool] = True  # its weights are smooth already: not Laplacian-smoothed (see synth)

    @staticmethod
    def draw(rng: np.random.Generator, frame: BodyFrame, label: str, length: str = "knee", knee_share: float = 0.3,
             solid: bool = False) -> Tube:
        """label: skirt, dress (length: mini, knee or midi) or long-coat; solid: see the field ``solid``."""
        hips_z = frame.joints["Hips"][2]
        index = {n: i for i, n in enumerate(frame.bone_names)}
        rest = [_apply(frame.to_rest[index[f"{p}UpLeg"]], np.stack([frame.joints[f"{p}Leg"], frame.joints[f"{p}Foot"]]))[:, 2]
                for p in ("Left", "Right")]
        knee_z, ankle_z = np.mean([r[0] for r in rest]), np.mean([r[1] for r in rest])
        if label == "skirt":
            top = hips_z + rng.uniform(0.02, 0.08)
            hem = top + (knee_z - top) * rng.uniform(0.45, 1.0)
            thickness, flare = rng.uniform(10, 13) * MM, rng.uniform(0.01, 0.08)
            pleats, pleat_amp = int(rng.integers(8, 20)), rng.uniform(0.0, 0.04)
        elif label == "dress":
            top = hips_z + rng.uniform(0.1, 0.17)
            if length == "mini":
                hem, flare = top + (knee_z - top) * rng.uniform(0.4, 0.65), rng.uniform(0.01, 0.06)
            elif length == "knee":
                hem, flare = knee_z + rng.uniform(-0.05, 0.04), rng.uniform(0.02, 0.1)
            elif length == "midi":
                hem, flare = knee_z - (knee_z - ankle_z) * rng.uniform(0.25, 0.55), rng.uniform(0.03, 0.14)
            else:
                raise ValueError(f"not a dress length: {length}")
            thickness = rng.uniform(10, 12) * MM
            pleats, pleat_amp = int(rng.integers(6, 16)), rng.uniform(0.0, 0.03)
        elif label == "long-coat":  # from the waist, so it rises gently over the hips of the coat's upper part
            top = hips_z + rng.uniform(0.08, 0.14)
            hem = knee_z - (knee_z - ankle_z) * rng.uniform(-0.15, 0.45)
            thickness, flare = rng.uniform(14, 20) * MM, rng.uniform(0.02, 0.07)
            pleats, pleat_amp = int(rng.integers(4, 8)), rng.uniform(0.0, 0.01)
        else:
            raise ValueError(f"not a loose shell: {label}")
        return Tube(label=label, top_z=float(top), hem_z=float(hem), thickness=thickness,
                    clearance=rng.uniform(3, 10) * MM, flare=flare, pleats=pleats, pleat_amp=pleat_amp,
                    pleat_phase=rng.uniform(0, 2 * np.pi), blend=LegBlend.from_frame(frame, top, knee_share), solid=solid)

    # ----------------------------------------------------------------------------------
    # Fitting, in the rest pose
    # ----------------------------------------------------------------------------------

    def fit(self, inner: np.ndarray) -> Tube:
        """Fit the profile around rest-pose surface points inner (M, 3); returns self."""
        length = self.top_z - self.hem_z
        count = max(int(np.ceil(length / TUBE_LEVEL_STEP)) + 1, 3)
        depths = np.linspace(0.0, length, count)
        z = self.top_z - depths
        order = np.argsort(inner[:, 2])
        zs = inner[order, 2]
        bands = []
        for level in z:
            lo, hi = np.searchsorted(zs, [level - TUBE_BAND, level + TUBE_BAND])
            bands.append(inner[order[lo:hi], :2])
        centres = np.zeros((count, 2))
        for k, band in enumerate(bands):
            centres[k] = 0.5 * (band.min(0) + band.max(0)) if len(band) else (centres[k - 1] if k else 0.0)
        centres = _moving_average(centres, TUBE_CENTRE_SMOOTH)
        half = np.full((count, 2), TUBE_MIN_HALF)
        outer_norm, inner_norm = np.ones(count), np.ones(count)
        for k, band in enumerate(bands):
            if not len(band):
                continue
            rel = band - centres[k]
            half[k] = np.maximum(np.abs(rel).max(0), TUBE_MIN_HALF)
            norm = np.linalg.norm(rel / half[k], axis=1)
            outer_norm[k], inner_norm[k] = norm.max(), norm.min()
        required = outer_norm[:, None] * half + self.thickness / 2 + self.clearance
        profile = required.copy()
        profile[0] = np.maximum(inner_norm[0] * half[0] - self.thickness / 2 - TUBE_TOP_INSET, 0.5 * half[0])
        profile[-1] += self.flare
        radii = np.stack([upper_concave_envelope(depths, profile[:, c]) for c in range(2)], 1)
        smoothed = _moving_average(radii, TUBE_PROFILE_SMOOTH)
        radii = np.concatenate([smoothed[:1], np.maximum(smoothed[1:], required[1:])])
        self.depths, self.centres, self.radii = depths, centres, radii
        self.d_centres = np.gradient(centres, depths, axis=0)
        self.d_radii = np.gradient(radii, depths, axis=0)
        hip_z = self.blend.hip_z
        self.z_low = hip_z - max(hip_z - self.hem_z, 0.0) * self.blend.rest_depth_factor() - VOLUME_MARGIN
        return self

    def surface_samples(self) -> np.ndarray:
        """Rest-pose points (K * A, 3) on the outer wall, for a shell around this one to contain."""
        phi = np.linspace(0, 2 * np.pi, TUBE_SAMPLE_ANGLES, endpoint=False)
        s = (self.depths / (self.top_z - self.hem_z))[:, None]
        scale = 1.0 + self.pleat_amp * s * 0.5 * (1.0 + np.sin(self.pleats * phi + self.pleat_phase))[None]
        rx = self.radii[:, :1] * scale + self.thickness / 2
        ry = self.radii[:, 1:] * scale + self.thickness / 2
        x = self.centres[:, :1] + rx * np.cos(phi)[None]
        y = self.centres[:, 1:] + ry * np.sin(phi)[None]
        z = np.broadcast_to((self.top_z - self.depths)[:, None], x.shape)
        return np.stack([x, y, z], -1).reshape(-1, 3)

    # ----------------------------------------------------------------------------------
    # The field, in the canonical pose
    # ----------------------------------------------------------------------------------

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        """Approximate signed distance (negative inside the shell's wall) at canonical points x (N, 3)."""
        out = np.full(len(x), FAR_DISTANCE)
        sel = np.flatnonzero((x[:, 2] >= self.z_low) & (x[:, 2] <= self.top_z + VOLUME_MARGIN))
        if not len(sel):
            return out
        rest = self.blend.to_rest_points(x[sel])
        length = self.top_z - self.hem_z
        centre = np.array([*self.centres.mean(0), self.top_z - length / 2])
        radius = float(np.hypot(self.radii.max() * (1 + self.pleat_amp) + np.ptp(self.centres, 0).max(), length / 2))
        out[sel] = bounded(self.rest_signed_distance, centre, radius + self.thickness, rest)
        return out

    def rest_signed_distance(self, q: np.ndarray) -> np.ndarray:
        """The shell's field at rest-pose points q (N, 3): first-order distance to the elliptic wall."""
        length = self.top_z - self.hem_z
        depth = self.top_z - q[:, 2]
        d = np.clip(depth, 0.0, length)

        def at(table: np.ndarray) -> np.ndarray:
            return np.stack([np.interp(d, self.depths, table[:, c]) for c in range(2)], 1)

        c, radii, dc, dr = at(self.centres), at(self.radii), at(self.d_centres), at(self.d_radii)
        rel = q[:, :2] - c
        angle = np.arctan2(rel[:, 1], rel[:, 0])
        pleat = 1.0 + self.pleat_amp * (d / length) * 0.5 * (1.0 + np.sin(self.pleats * angle + self.pleat_phase))
        radii = radii * pleat[:, None]
        dr = dr * pleat[:, None]
        u = rel / radii
        r = np.maximum(np.linalg.norm(u, axis=1), 1e-6)
        g_xy = rel / radii**2 / r[:, None]
        # d/dz = -d/d(depth): the axis and radii move with height, which tilts the wall.
        g_z = (u * (dc / radii + rel * dr / radii**2)).sum(1) / r
        grad = np.sqrt((g_xy**2).sum(1) + g_z**2)
        wall = (r - 1.0) / np.maximum(grad, 1e-9)
        shell = (wall if self.solid else np.abs(wall)) - self.thickness / 2
        return np.maximum(shell, np.maximum(-depth, depth - length))

    def skin(self, x: np.ndarray, carried: np.ndarray, bone_names) -> np.ndarray:
        """Skinning weights (N, J) at canonical shell vertices x (N, 3): the leg blend, not the carried ones."""
        index = {n: i for i, n in enumerate(bone_names)}
        out = np.zeros_like(carried)
        out[:, [index[b] for b in LEG_BONES]] = self.blend.weights(x)
        return out
