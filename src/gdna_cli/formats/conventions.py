"""Axis conventions shared by every file format.

gdna-cli works in metres, Z up, the body facing -Y (the body model's own convention). Formats
with other axes convert at their boundary with one proper rotation each:

- glTF is Y up with the front facing +Z: a point (x, y, z) is written as (x, z, -y);
- BVH is Y up with the subject facing +Z: a BVH point (x, y, z) is read as (x, -z, y).
"""

from __future__ import annotations

import numpy as np

UP_AXIS = 2  # Z
FRONT = np.array([0.0, -1.0, 0.0])  # the body faces -Y
# Our axes -> glTF's: x -> x, z (up) -> y, -y (front) -> z.
TO_GLTF = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
# Rig axes from BVH axes: x -> x, y (up) -> z, z (forward) -> -y.
BVH_TO_RIG = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
