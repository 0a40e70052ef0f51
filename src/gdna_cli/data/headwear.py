"""Free volumes around the head and neck: a hoodie's hood, a ponytail and a cap's peak.

Each is a field (negative inside) unioned with the body and the offset garments, like
``LongHair``; ``skin`` gives its vertices' weights from the carried (closest-body-point) ones.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from gdna_cli.data.garments import MM, BodyFrame, HatDome, ValueNoise, bounded, smoothstep

# A hood rests on the upper back and shoulders: this share of its weights goes to the chest bone
# (Spine1), the rest stays with the closest body point (neck and shoulders), so it turns with the
# torso, not with the head.
HOOD_CHEST_SHARE = 0.6
# Smooth-union radius (m) between a hood's rim and its bag: cloth, not two blobs.
HOOD_BLEND = 0.025
# Polyline segments along a ponytail's centre curve.
PONYTAIL_SEGMENTS = 10


def smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum of two fields (radius k, m)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def ellipsoid_distance(p: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Approximate signed distance of an axis-aligned ellipsoid at local points p (N, 3)."""
    k0 = np.linalg.norm(p / radii, axis=1)
    k1 = np.linalg.norm(p / radii**2, axis=1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def _band(frame: BodyFrame, group: str, z: float, half: float = 0.015) -> np.ndarray:
    """Body vertices (M, 3) of a group (weight > 0.5) within half (m) of height z."""
    v = frame.vertices[frame.groups[:, frame.group_index[group]] > 0.5]
    return v[np.abs(v[:, 2] - z) < half]


@dataclasses.dataclass
class Hood:
    """A hood lying down: a thick rolled rim around the neck (higher at the back) smoothly joined
    to a flattened bag on the upper back."""

    rim_centre: np.ndarray  # (3,)
    rim_axes: np.ndarray  # (3, 3) rows: across, forward-back, the rim plane's normal
    rim_radii: np.ndarray  # (2,) half-axes of the rim's centre line
    rim_thickness: float  # radius (m) of the rolled rim
    bag_centre: np.ndarray
    bag_radii: np.ndarray  # (3,)
    noise: ValueNoise
    label: str = "hoodie"
    loose: ClassVar[bool] = True

    @staticmethod
    def draw(rng: np.random.Generator, frame: BodyFrame) -> Hood:
        neck = frame.joints["Neck"]
        base_z = neck[2] - rng.uniform(0.0, 0.02)
        band = _band(frame, "head", base_z + 0.02)
        centre_xy = 0.5 * (band[:, :2].min(0) + band[:, :2].max(0)) if len(band) else neck[:2]
        extent = 0.5 * (band[:, :2].max(0) - band[:, :2].min(0)) if len(band) else np.array([0.06, 0.06])
        rim_thickness = rng.uniform(0.022, 0.035)
        tilt = np.deg2rad(rng.uniform(15, 30))  # the back of the rim sits higher than the front
        normal = np.array([0.0, -np.sin(tilt), np.cos(tilt)])
        across = np.array([1.0, 0.0, 0.0])
        forward = np.cross(normal, across)
        rim_radii = extent + rim_thickness * 0.7 + rng.uniform(0.012, 0.028)
        back = _band(frame, "torso", base_z - 0.1, 0.02)
        back = back[np.abs(back[:, 0] - neck[0]) < 0.05]
        back_y = back[:, 1].max() if len(back) else neck[1] + 0.1
        bag_radii = np.array([rng.uniform(0.11, 0.15), rng.uniform(0.035, 0.05), rng.uniform(0.09, 0.13)])
        bag_centre = np.array([neck[0], back_y + bag_radii[1] * 0.3, base_z - rng.uniform(0.05, 0.08)])
        return Hood(rim_centre=np.array([*centre_xy, base_z]), rim_axes=np.stack([across, forward, normal]),
                    rim_radii=rim_radii, rim_thickness=rim_thickness, bag_centre=bag_centre, bag_radii=bag_radii,
                    noise=ValueNoise.draw(rng, cell=rng.uniform(0.03, 0.06), amp=rng.uniform(1.0, 2.5) * MM))

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        centre = 0.5 * (self.rim_centre + self.bag_centre)
        radius = float(np.linalg.norm(self.rim_centre - self.bag_centre) / 2 + max(self.rim_radii.max(), self.bag_radii.max())
                       + self.rim_thickness)
        return bounded(self._sdf, centre, radius, x)

    def _sdf(self, x: np.ndarray) -> np.ndarray:
        local = (x - self.rim_centre) @ self.rim_axes.T
        rho = np.hypot(local[:, 0], local[:, 1])
        phi = np.arctan2(local[:, 1], local[:, 0])
        ring = 1.0 / np.hypot(np.cos(phi) / self.rim_radii[0], np.sin(phi) / self.rim_radii[1])
        rim = np.hypot(rho - ring, local[:, 2]) - self.rim_thickness
        bag = ellipsoid_distance(x - self.bag_centre, self.bag_radii)
        return smooth_min(rim, bag, HOOD_BLEND) - self.noise(x)

    def skin(self, x: np.ndarray, carried: np.ndarray, bone_names) -> np.ndarray:
        chest = np.zeros_like(carried)
        chest[:, list(bone_names).index("Spine1")] = 1.0
        return (1.0 - HOOD_CHEST_SHARE) * carried + HOOD_CHEST_SHARE * chest


@dataclasses.dataclass
class Ponytail:
    """Long hair tied back: a tapered, gently curved tail hanging from a tie at the back of the head."""

    curve: np.ndarray  # (S + 1, 3) centre line from the tie to the tip
    radii: np.ndarray  # (S + 1,)
    ridges: int  # strand ridges around the tail
    ridge_amp: float
    ridge_phase: float
    ridge_twist: float  # radians the ridges turn along the tail
    label: str = "hair-ponytail"
    loose: ClassVar[bool] = True

    @staticmethod
    def draw(rng: np.random.Generator, frame: BodyFrame) -> Ponytail:
        head, tail = frame.joints["Head"], frame.tails["Head"]
        centre = 0.5 * (head + tail)
        tie_z = centre[2] + rng.uniform(-0.04, 0.03)  # low to high ponytails
        band = _band(frame, "head", tie_z, 0.01)
        band = band[np.abs(band[:, 0] - centre[0]) < 0.03]
        back_y = band[:, 1].max() if len(band) else centre[1] + 0.09
        tie = np.array([centre[0], back_y + 0.004, tie_z])
        length = rng.uniform(0.14, 0.32)
        out = rng.uniform(0.04, 0.08)  # how far the tail stands off the head before it falls
        ctrl = np.stack([tie, tie + np.array([0.0, out, -0.02]), tie + np.array([rng.uniform(-0.02, 0.02), out * 0.8, -length])])
        t = np.linspace(0.0, 1.0, PONYTAIL_SEGMENTS + 1)[:, None]
        curve = (1 - t) ** 2 * ctrl[0] + 2 * (1 - t) * t * ctrl[1] + t**2 * ctrl[2]  # a quadratic Bezier
        r_tie, r_max = rng.uniform(0.01, 0.015), rng.uniform(0.022, 0.038)
        tt = t[:, 0]
        radii = (r_tie + (r_max - r_tie) * smoothstep(tt, 0.0, 0.25)) * (1.0 - 0.75 * smoothstep(tt, 0.35, 1.0))
        return Ponytail(curve=curve, radii=radii, ridges=int(rng.integers(5, 10)), ridge_amp=rng.uniform(1.0, 2.5) * MM,
                        ridge_phase=rng.uniform(0, 2 * np.pi), ridge_twist=rng.uniform(-3, 3))

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        lo, hi = self.curve.min(0), self.curve.max(0)
        return bounded(self._sdf, 0.5 * (lo + hi), float(np.linalg.norm(hi - lo) / 2 + self.radii.max()), x)

    def _sdf(self, x: np.ndarray) -> np.ndarray:
        best = np.full(len(x), np.inf)
        ridge = np.zeros(len(x))
        total = len(self.curve) - 1
        for i in range(total):
            a, b = self.curve[i], self.curve[i + 1]
            ab = b - a
            h = np.clip(((x - a) @ ab) / (ab @ ab), 0.0, 1.0)
            radial = x - (a + h[:, None] * ab)
            dist = np.linalg.norm(radial, axis=1) - (self.radii[i] + h * (self.radii[i + 1] - self.radii[i]))
            better = dist < best
            if better.any():
                axis = ab / np.linalg.norm(ab)
                e1 = np.cross(axis, [1.0, 0.0, 0.0])
                e1 /= np.linalg.norm(e1)
                e2 = np.cross(axis, e1)
                angle = np.arctan2(radial[better] @ e2, radial[better] @ e1)
                along = (i + h[better]) / total
                ridge[better] = self.ridge_amp * np.sin(self.ridges * angle + self.ridge_phase + self.ridge_twist * along)
                best = np.where(better, dist, best)
        return best - ridge


@dataclasses.dataclass
class Brim:
    """A baseball cap's peak: a thin, slightly curved elliptic slab at the front edge of the crown."""

    centre: np.ndarray
    axes: np.ndarray  # (3, 3) rows: across, forward (tilted down), up
    half: np.ndarray  # (2,) half-axes across and forward
    thickness: float
    curve: float  # how far (m) the sides bend down
    label: str = "hat"
    loose: ClassVar[bool] = False
    skin_ignores_carried: ClassVar[bool] = True

    @staticmethod
    def draw(rng: np.random.Generator, frame: BodyFrame, dome: HatDome) -> Brim:
        head = dome.centre(frame)
        v = frame.vertices[frame.groups[:, frame.group_index["head"]] > 0.5]
        fc = dome.front_cos
        front_dir = np.array([0.0, -np.sqrt(1 - fc**2), fc])
        rel = v - head
        front = v[np.argmax(rel @ front_dir)]  # the head's surface where the crown's edge is at the front
        edge = front + front_dir * dome.thickness
        band = np.abs(rel[:, 2] - (edge[2] - head[2])) < 0.015
        half_width = 0.5 * np.ptp(v[band, 0]) if band.sum() > 2 else 0.075
        tilt = np.deg2rad(rng.uniform(5, 18))
        forward = np.array([0.0, -np.cos(tilt), -np.sin(tilt)])
        across = np.array([1.0, 0.0, 0.0])
        up = np.cross(across, forward)
        reach = rng.uniform(0.055, 0.08)  # in front of the crown
        back = 0.06  # behind the crown's edge, hidden in the head
        centre = edge + forward * (reach - back) / 2
        return Brim(centre=centre, axes=np.stack([across, forward, up]),
                    half=np.array([half_width * rng.uniform(0.85, 1.0), (reach + back) / 2]),
                    thickness=rng.uniform(5, 8) * MM, curve=rng.uniform(0.0, 0.02))

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        return bounded(self._sdf, self.centre, float(self.half.max() + self.curve + self.thickness), x)

    def _sdf(self, x: np.ndarray) -> np.ndarray:
        local = (x - self.centre) @ self.axes.T
        u = local[:, :2] / self.half
        r = np.maximum(np.linalg.norm(u, axis=1), 1e-6)
        grad = np.linalg.norm(local[:, :2] / self.half**2, axis=1) / r
        outline = (r - 1.0) / np.maximum(grad, 1e-9)
        height = local[:, 2] + self.curve * np.clip(u[:, 0], -1, 1) ** 2
        slab = np.abs(height) - self.thickness / 2
        rounding = self.thickness / 2 * 0.8
        q = np.stack([outline + rounding, slab + rounding], 1)
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(1), 0.0) - rounding

    def skin(self, x: np.ndarray, carried: np.ndarray, bone_names) -> np.ndarray:
        out = np.zeros_like(carried)
        out[:, list(bone_names).index("Head")] = 1.0
        return out
