"""Binary little-endian PLY building blocks shared by the avatar file and plain mesh output."""

from __future__ import annotations

import numpy as np

BASE_PROPS = ("x", "y", "z", "nx", "ny", "nz")
FACE_DTYPE = np.dtype([("n", "u1"), ("i", "<i4", (3,))])


def ply_header(num_vertices: int, num_faces: int, float_props: tuple[str, ...], comments: list[str] = ()) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", *comments, f"element vertex {num_vertices}"]
    lines += [f"property float {p}" for p in float_props]
    lines += [f"element face {num_faces}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(lines) + "\n").encode("ascii")


def face_block(faces: np.ndarray) -> bytes:
    block = np.empty(len(faces), FACE_DTYPE)
    block["n"] = 3
    block["i"] = faces
    return block.tobytes()
