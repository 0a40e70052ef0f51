"""A pose sequence in memory: T frames of local rotations and root translations for one rig.

The leaf of the pose formats: the ``.npz`` reader (:mod:`gdna_cli.formats.poses`) and the BVH
importer (:mod:`gdna_cli.formats.bvh`) both return one.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from gdna_cli.errors import PoseFormatError


@dataclasses.dataclass
class PoseSequence:
    """T frames of one rig. rotvec: (T, J, 3) float32; transl: (T, 3) float32."""

    rig: str
    bone_names: tuple[str, ...]
    rotvec: np.ndarray
    transl: np.ndarray
    fps: float
    source: str = ""

    @property
    def num_frames(self) -> int:
        return int(self.rotvec.shape[0])

    def frames(self, spec: str | None) -> PoseSequence:
        """A slice of frames, ``a:b:step`` in Python's slice syntax (``None`` or ``""`` keeps all)."""
        if not spec:
            return self
        sl = parse_frame_slice(spec)
        idx = np.arange(self.num_frames)[sl]
        if idx.size == 0:
            raise PoseFormatError(f"frames {spec!r} selects no frame of a {self.num_frames}-frame pose")
        step = sl.step or 1
        return dataclasses.replace(
            self, rotvec=self.rotvec[idx], transl=self.transl[idx], fps=self.fps / abs(step)
        )


def parse_frame_slice(spec: str) -> slice:
    """``"10"``, ``"0:30"``, ``"::2"``, ``"5:-5:3"`` -> slice. One frame index gives a one-frame slice."""
    parts = spec.split(":")
    try:
        nums = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise PoseFormatError(f"frames {spec!r}: expected a:b:step with integers") from None
    if len(nums) == 1:
        if nums[0] is None:
            raise PoseFormatError("frames: empty frame selection")
        i = nums[0]
        return slice(i, i + 1 if i != -1 else None)
    if len(nums) > 3:
        raise PoseFormatError(f"frames {spec!r}: expected a:b:step")
    if len(nums) == 3 and nums[2] == 0:
        raise PoseFormatError(f"frames {spec!r}: step must not be zero")
    return slice(*nums)
