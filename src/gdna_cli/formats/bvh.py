"""BVH motion files: parsing, retargeting CMU-skeleton motion onto the Anny rig, and export.

Retargeting (``bvh_to_pose``):
- axes: BVH is Y up with the subject facing +Z; the rig is Z up facing -Y. ``BVH_TO_RIG`` maps
  one frame to the other (x stays, BVH y becomes rig z, BVH z becomes rig -y);
- rest pose: CMU rests in a T-pose, Anny in an A-pose. For every bone a fixed rotation
  ``delta_j`` aligns the rig's rest bone directions with the BVH's rest directions, and the
  rig's global bone rotation is ``Q_j = C G_j C^T delta_j`` (G_j: the BVH global rotation, C:
  the axis change), so that every posed bone points where the mocap bone points;
- units: root positions are scaled by the ratio of the rig's leg length to the BVH's leg
  length, which absorbs both the file's units and the performer's size. The BVH floor (y = 0)
  is put at the rig's floor (its lowest rest vertex).

Export (``pose_to_bvh``) writes the rig's own rest skeleton (an A-pose, metres) with ZYX Euler
channels; importing it back is exact up to float precision.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from gdna_cli.errors import PoseFormatError
from gdna_cli.fileio import atomic_output
from gdna_cli.formats.conventions import BVH_TO_RIG
from gdna_cli.formats.sequence import PoseSequence
from gdna_cli.rotations import (
    euler_to_matrix,
    kabsch,
    matrix_to_euler_zyx,
    matrix_to_rotvec,
    rotation_between,
    rotvec_to_matrix,
)

# CMU names that differ from the rig's bone names.
BONE_ALIASES = {
    "LFingers": "LeftHandFinger1",
    "RFingers": "RightHandFinger1",
    "LeftHandIndex1": "LeftHandFinger1",
    "RightHandIndex1": "RightHandFinger1",
}
# Bones a file may lack (hands of simplified CMU exports); they keep the rest rotation.
OPTIONAL_BONES = frozenset({"LThumb", "LeftFingerBase", "LeftHandFinger1", "RThumb", "RightFingerBase", "RightHandFinger1"})
# Bone vectors shorter than this fraction of the leg length carry no direction.
MIN_BONE_FRACTION = 1e-3
EXPORT_CHANNEL_ORDER = "ZYX"
# Frame times are printed rounded (CMU: .0083333 s), so a frame rate this close to a whole
# number is snapped to it on import.
FPS_SNAP = 1e-2
EXPORT_FLOAT_DIGITS = 6


@dataclasses.dataclass
class BvhSkeleton:
    """A parsed BVH hierarchy. offsets, end_sites: (J, 3) in file units (end_sites NaN when absent)."""

    names: list[str]
    parents: list[int]
    offsets: np.ndarray
    channels: list[list[str]]
    end_sites: np.ndarray


@dataclasses.dataclass
class BvhMotion:
    skeleton: BvhSkeleton
    frames: np.ndarray  # (T, total channels)
    frame_time: float


# --------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------

_VALID_CHANNELS = {"Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"}


class _Tokens:
    def __init__(self, text: str, name: str):
        self.items = [(tok, n + 1) for n, line in enumerate(text.splitlines()) for tok in line.split()]
        self.pos = 0
        self.name = name

    def fail(self, msg: str) -> PoseFormatError:
        line = self.items[min(self.pos, len(self.items) - 1)][1] if self.items else 0
        return PoseFormatError(f"{self.name}: line {line}: {msg}")

    def next(self) -> str:
        if self.pos >= len(self.items):
            raise self.fail("unexpected end of file")
        tok = self.items[self.pos][0]
        self.pos += 1
        return tok

    def expect(self, word: str) -> None:
        tok = self.next()
        if tok != word:
            self.pos -= 1
            raise self.fail(f"expected {word!r}, found {tok!r}")

    def floats(self, n: int) -> list[float]:
        out = []
        for _ in range(n):
            tok = self.next()
            try:
                out.append(float(tok))
            except ValueError:
                self.pos -= 1
                raise self.fail(f"expected a number, found {tok!r}") from None
        return out


def parse_bvh(text: str, name: str = "BVH") -> BvhMotion:
    """Parse BVH text. Raises :class:`PoseFormatError` naming the line of the first problem."""
    tok = _Tokens(text, name)
    if not tok.items:
        raise PoseFormatError(f"{name}: empty file")
    tok.expect("HIERARCHY")
    tok.expect("ROOT")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    end_sites: list[list[float]] = []

    def open_joint(parent: int) -> int:
        """Read a joint's name, OFFSET and CHANNELS; returns its index."""
        index = len(names)
        names.append(tok.next())
        parents.append(parent)
        end_sites.append([np.nan] * 3)
        tok.expect("{")
        tok.expect("OFFSET")
        offsets.append(tok.floats(3))
        tok.expect("CHANNELS")
        count = tok.floats(1)[0]
        if count != int(count) or not 0 <= count <= 6:
            raise tok.fail(f"bad channel count {count:g}")
        chans = [tok.next() for _ in range(int(count))]
        bad = [c for c in chans if c not in _VALID_CHANNELS]
        if bad:
            raise tok.fail(f"unknown channel {bad[0]!r}")
        channels.append(chans)
        return index

    # Iterative over an explicit stack of open joints, so any nesting depth parses.
    stack = [open_joint(-1)]
    while stack:
        word = tok.next()
        if word == "}":
            stack.pop()
        elif word == "JOINT":
            stack.append(open_joint(stack[-1]))
        elif word == "End":
            tok.expect("Site")
            tok.expect("{")
            tok.expect("OFFSET")
            end_sites[stack[-1]] = tok.floats(3)
            tok.expect("}")
        else:
            tok.pos -= 1
            raise tok.fail(f"expected JOINT, End Site or '}}', found {word!r}")
    tok.expect("MOTION")
    tok.expect("Frames:")
    num_frames = tok.floats(1)[0]
    tok.expect("Frame")
    tok.expect("Time:")
    frame_time = tok.floats(1)[0]
    if num_frames != int(num_frames) or num_frames < 1:
        raise tok.fail(f"bad frame count {num_frames:g}")
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise tok.fail(f"bad frame time {frame_time:g}")
    width = sum(len(c) for c in channels)
    available = len(tok.items) - tok.pos
    if available < int(num_frames) * width:
        raise tok.fail(f"the header promises {int(num_frames)} frames of {width} channels, the file holds {available} values")
    # Files that hold more frames than their header says are common; like most readers, keep the declared ones.
    values = tok.floats(int(num_frames) * width) if width else []
    frames = np.asarray(values, dtype=np.float64).reshape(int(num_frames), width)
    if not np.isfinite(frames).all():
        raise PoseFormatError(f"{name}: motion data contains NaN or infinite values")
    skeleton = BvhSkeleton(names, parents, np.asarray(offsets, dtype=np.float64), channels,
                           np.asarray(end_sites, dtype=np.float64))
    return BvhMotion(skeleton, frames, float(frame_time))


def read_bvh(path: Path | str) -> BvhMotion:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise PoseFormatError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise PoseFormatError(f"{path}: is a folder, expected a BVH file") from None
    except UnicodeDecodeError:
        raise PoseFormatError(f"{path}: not a text BVH file") from None
    except OSError as exc:
        raise PoseFormatError(f"{path}: cannot read ({exc.strerror})") from None
    return parse_bvh(text, str(path))


def global_rotations(motion: BvhMotion) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-frame global joint rotations (T, J, 3, 3) and root positions (T, 3), BVH axes, float64."""
    sk = motion.skeleton
    frames = torch.from_numpy(motion.frames)
    num_t = frames.shape[0]
    local = torch.eye(3, dtype=torch.float64).repeat(num_t, len(sk.names), 1, 1)
    root_pos = torch.zeros(num_t, 3, dtype=torch.float64)
    col = 0
    for j, chans in enumerate(sk.channels):
        rot_axes, rot_cols = "", []
        for c in chans:
            if c.endswith("rotation"):
                rot_axes += c[0]
                rot_cols.append(col)
            elif j == 0:
                root_pos[:, "XYZ".index(c[0])] = frames[:, col]
            col += 1
        if rot_axes:
            angles = torch.deg2rad(frames[:, rot_cols])
            local[:, j] = euler_to_matrix(angles, rot_axes)
    glob = [local[:, 0]]
    for j in range(1, len(sk.names)):
        glob.append(glob[sk.parents[j]] @ local[:, j])
    root_pos = root_pos + torch.from_numpy(sk.offsets[0])
    return torch.stack(glob, dim=1), root_pos


# --------------------------------------------------------------------------------------
# Retargeting
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class RigSkeleton:
    """The rig's rest skeleton for retargeting: names, parents, heads/tails (J, 3), floor height."""

    names: tuple[str, ...]
    parents: tuple[int, ...]
    heads: np.ndarray
    tails: np.ndarray
    floor: float

    @staticmethod
    def from_body(betas=None) -> RigSkeleton:
        from gdna_cli.body import load_body_model

        body = load_body_model()
        with torch.no_grad():
            rest = body.rest(body.neutral_betas() if betas is None else betas)
        return RigSkeleton(
            body.bone_names,
            body.parents,
            rest.joints[0].double().numpy(),
            rest.tails[0].double().numpy(),
            float(rest.vertices[0, :, 2].min()),
        )

    def leg_length(self) -> float:
        i = {n: k for k, n in enumerate(self.names)}
        h = self.heads
        return float(np.linalg.norm(h[i["LeftLeg"]] - h[i["LeftUpLeg"]]) + np.linalg.norm(h[i["LeftFoot"]] - h[i["LeftLeg"]]))

    def bone_vectors(self, j: int) -> list[np.ndarray]:
        """The vectors from bone j's head to its children's heads (or to its tail when a leaf)."""
        kids = [k for k, p in enumerate(self.parents) if p == j]
        vecs = [self.heads[k] - self.heads[j] for k in kids]
        return vecs if kids else [self.tails[j] - self.heads[j]]


def _match_bones(sk: BvhSkeleton, rig: RigSkeleton, name: str) -> list[int]:
    """For every rig bone, the BVH joint index (-1 when an optional bone is absent)."""
    bvh_index = {BONE_ALIASES.get(n, n): k for k, n in enumerate(sk.names)}
    missing = [b for b in rig.names if b not in bvh_index and b not in OPTIONAL_BONES]
    if missing:
        raise PoseFormatError(
            f"{name}: not a CMU-skeleton BVH (rig cmu_mb); missing joints {', '.join(missing[:6])}"
            + (" ..." if len(missing) > 6 else "")
        )
    mapping = [bvh_index.get(b, -1) for b in rig.names]
    for j, k in enumerate(mapping):
        p = rig.parents[j]
        if j == 0 and k != 0:
            raise PoseFormatError(f"{name}: the root joint must be {rig.names[0]!r}, found {sk.names[0]!r}")
        if p >= 0 and k >= 0 and sk.parents[k] != mapping[p]:
            raise PoseFormatError(f"{name}: joint {sk.names[k]!r} should be a child of {rig.names[p]!r}")
    return mapping


def _bvh_bone_vectors(sk: BvhSkeleton, k: int, rig_children: list[int], mapping: list[int]) -> list[np.ndarray]:
    """BVH vectors matching :meth:`RigSkeleton.bone_vectors` for the BVH joint k."""
    if rig_children:
        return [sk.offsets[mapping[c]] if mapping[c] >= 0 else np.full(3, np.nan) for c in rig_children]
    return [sk.end_sites[k]]


def rest_alignment(sk: BvhSkeleton, rig: RigSkeleton, mapping: list[int], bvh_scale: float) -> torch.Tensor:
    """delta_j (J, 3, 3): rotations taking the rig's rest bone vectors onto the BVH's (in rig axes)."""
    min_len = MIN_BONE_FRACTION * rig.leg_length()
    deltas = torch.eye(3, dtype=torch.float64).repeat(len(rig.names), 1, 1)
    for j in range(1, len(rig.names)):
        k = mapping[j]
        if k < 0:
            continue
        kids = [m for m, p in enumerate(rig.parents) if p == j]
        src, dst = [], []
        for a, b in zip(rig.bone_vectors(j), _bvh_bone_vectors(sk, k, kids, mapping)):
            b = BVH_TO_RIG @ b * bvh_scale
            if np.linalg.norm(a) > min_len and np.isfinite(b).all() and np.linalg.norm(b) > min_len:
                src.append(a / np.linalg.norm(a))
                dst.append(b / np.linalg.norm(b))
        if len(src) == 1:
            deltas[j] = rotation_between(torch.from_numpy(src[0]), torch.from_numpy(dst[0]))
        elif len(src) > 1:
            deltas[j] = kabsch(torch.from_numpy(np.stack(src)), torch.from_numpy(np.stack(dst)))
    return deltas


def _bvh_leg_length(sk: BvhSkeleton, mapping: list[int], rig: RigSkeleton) -> float:
    i = {n: k for k, n in enumerate(rig.names)}
    leg = np.linalg.norm(sk.offsets[mapping[i["LeftLeg"]]]) + np.linalg.norm(sk.offsets[mapping[i["LeftFoot"]]])
    if not leg > 0:
        raise PoseFormatError("BVH: the left leg has zero length; cannot infer the units")
    return float(leg)


def bvh_to_pose(
    path: Path | str,
    *,
    center: bool = False,
    ground: bool = True,
    rig: RigSkeleton | None = None,
    source: str | None = None,
) -> PoseSequence:
    """Retarget a CMU-skeleton BVH file onto the rig.

    center: move the first frame's root over the origin (horizontally), for clips meant to play
    in place. ground: shift the clip vertically so that its lowest bone point over all frames is
    as high as the rest pose's lowest bone point (feet on the rig's floor); performers' feet and
    pelvis proportions differ from the rig's, so the mocap floor alone would leave the feet
    floating or sunk. rig: the rest skeleton to retarget to (the neutral Anny body by default).
    """
    from gdna_cli.body import RIG

    path = Path(path)
    motion = read_bvh(path)
    rig = rig or RigSkeleton.from_body()
    sk = motion.skeleton
    mapping = _match_bones(sk, rig, str(path))
    scale = rig.leg_length() / _bvh_leg_length(sk, mapping, rig)
    deltas = rest_alignment(sk, rig, mapping, scale)
    glob, root_pos = global_rotations(motion)  # BVH axes
    c = torch.from_numpy(BVH_TO_RIG)
    num_t = glob.shape[0]
    q = torch.eye(3, dtype=torch.float64).repeat(num_t, len(rig.names), 1, 1)
    for j, k in enumerate(mapping):
        if k >= 0:
            q[:, j] = c @ glob[:, k] @ c.T @ deltas[j]
        else:  # an absent optional bone follows its parent rigidly
            q[:, j] = q[:, rig.parents[j]]
    local = torch.empty_like(q)
    local[:, 0] = q[:, 0]
    parents = torch.tensor(rig.parents[1:])
    local[:, 1:] = q[:, parents].transpose(-1, -2) @ q[:, 1:]
    rotvec = matrix_to_rotvec(local).numpy()
    root = (root_pos * scale) @ c.T  # rig axes, metres
    transl = root.numpy() - rig.heads[0] + np.array([0.0, 0.0, rig.floor])
    if center:
        transl[:, :2] -= transl[:1, :2]
    if ground:
        transl[:, 2] += ground_offset(rotvec, transl, rig)
    fps = 1.0 / motion.frame_time
    fps = float(round(fps)) if abs(fps - round(fps)) < FPS_SNAP else fps
    return PoseSequence(
        rig=RIG,
        bone_names=tuple(rig.names),
        rotvec=rotvec.astype(np.float32),
        transl=transl.astype(np.float32),
        fps=fps,
        source=source if source is not None else f"BVH {path.name}",
    )


def ground_offset(rotvec: np.ndarray, transl: np.ndarray, rig: RigSkeleton) -> float:
    """The vertical shift putting a clip's lowest bone point (heads and tails) at the rest pose's lowest."""
    from gdna_cli.body import forward_kinematics, transform_points

    heads = torch.from_numpy(rig.heads).float()
    tails = torch.from_numpy(rig.tails).float()
    num_t = rotvec.shape[0]
    transforms = forward_kinematics(
        torch.from_numpy(rotvec).float(), torch.from_numpy(transl).float(), heads.expand(num_t, -1, -1), rig.parents
    )
    posed = torch.cat([transform_points(transforms, heads), transform_points(transforms, tails)], dim=1)
    rest_low = float(torch.cat([heads, tails])[:, 2].min())
    return rest_low - float(posed[..., 2].min())


# --------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------


def pose_to_bvh(seq: PoseSequence, path: Path | str, *, rig: RigSkeleton | None = None) -> Path:
    """Write a pose as a skeleton-only BVH (the rig's rest skeleton in metres, Y up, ZYX channels)."""
    rig = rig or RigSkeleton.from_body()
    if tuple(seq.bone_names) != tuple(rig.names):
        raise PoseFormatError("pose bone_names do not match the rig; cannot export BVH")
    c_t = BVH_TO_RIG.T  # rig -> BVH
    fmt = f"{{:.{EXPORT_FLOAT_DIGITS}f}}"
    children: dict[int, list[int]] = {j: [] for j in range(len(rig.names))}
    for j, p in enumerate(rig.parents[1:], start=1):
        children[p].append(j)
    lines = ["HIERARCHY"]

    def vec(v: np.ndarray) -> str:
        return " ".join(fmt.format(float(x)) for x in v)

    def write(j: int, depth: int) -> None:
        pad = "\t" * depth
        kind = "ROOT" if j == 0 else "JOINT"
        offset = np.zeros(3) if j == 0 else c_t @ (rig.heads[j] - rig.heads[rig.parents[j]])
        chans = "CHANNELS 6 Xposition Yposition Zposition " if j == 0 else "CHANNELS 3 "
        chans += " ".join(f"{a}rotation" for a in EXPORT_CHANNEL_ORDER)
        lines.extend([f"{pad}{kind} {rig.names[j]}", f"{pad}{{", f"{pad}\tOFFSET {vec(offset)}", f"{pad}\t{chans}"])
        for k in children[j]:
            write(k, depth + 1)
        if not children[j]:
            end = c_t @ (rig.tails[j] - rig.heads[j])
            lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {vec(end)}", f"{pad}\t}}"])
        lines.append(f"{pad}}}")

    write(0, 0)
    rot = rotvec_to_matrix(torch.from_numpy(seq.rotvec.astype(np.float64)))  # (T, J, 3, 3) rig axes
    c = torch.from_numpy(BVH_TO_RIG)
    # Rest frames of the exported skeleton are world-aligned, so the BVH local rotation is the
    # rig's local rotation expressed in BVH axes.
    euler = np.rad2deg(matrix_to_euler_zyx(c.T @ rot @ c).numpy())  # (T, J, 3)
    root = (seq.transl.astype(np.float64) + rig.heads[0] - np.array([0.0, 0.0, rig.floor])) @ c_t.T
    lines += ["MOTION", f"Frames: {seq.num_frames}", f"Frame Time: {1.0 / seq.fps:.8f}"]
    for t in range(seq.num_frames):
        values = np.concatenate([root[t], euler[t].reshape(-1)])
        lines.append(" ".join(fmt.format(float(x)) for x in values))
    with atomic_output(Path(path)) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return Path(path)
