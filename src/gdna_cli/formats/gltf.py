"""Rigged glTF 2.0 binary (.glb) export of an avatar, optionally with a pose sequence as an animation.

The file holds one skinned mesh (POSITION, NORMAL, JOINTS_0, WEIGHTS_0: each vertex's top
:data:`MAX_INFLUENCES` bones, renormalised), the rig as a node hierarchy (one node per bone,
named after it, at its canonical head), the inverse bind matrices of the canonical pose the
mesh is stored in, and, given a pose, one animation with a translation and a rotation channel
per bone (linear, one key per frame at the pose's fps).

Axes: gdna-cli is metres, Z up, the body facing -Y; glTF is Y up with the front facing +Z.
A point (x, y, z) is written as (x, z, -y), a proper rotation (:data:`TO_GLTF`).

Bind pose: every joint node carries only a translation (its head relative to its parent's
head), so at rest the joints' global transforms are pure translations G_j and the inverse
bind matrices are their inverses. A frame's LBS transform M_j (canonical -> posed, see
:func:`gdna_cli.formats.avatar.pose_transforms`) is reproduced by giving joint j the global transform
M_j G_j; its local transform is (M_p G_p)^-1 M_j G_j, a rotation and a translation.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import torch

from gdna_cli import __version__
from gdna_cli.fileio import atomic_output
from gdna_cli.formats.avatar import Avatar, pose_transforms
from gdna_cli.formats.conventions import TO_GLTF
from gdna_cli.geometry import top_k_weights

__all__ = ["TO_GLTF", "write_glb", "read_glb", "glb_document", "top_weights"]

# glTF skinning influences per vertex in one JOINTS_0/WEIGHTS_0 set.
MAX_INFLUENCES = 4

_GLB_MAGIC = 0x46546C67  # "glTF"
_GLB_VERSION = 2
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_FLOAT, _UINT, _USHORT, _UBYTE = 5126, 5125, 5123, 5121
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TRIANGLES = 4


def top_weights(weights: np.ndarray, k: int = MAX_INFLUENCES) -> tuple[np.ndarray, np.ndarray]:
    """The k largest weights per vertex (:func:`gdna_cli.geometry.top_k_weights`) as glTF stores them.

    weights: (V, J) -> joint indices (V, k) int64, weights (V, k) float32 (descending) that sum
    to exactly 1 in float32. Slots with zero weight get joint 0 (glTF's convention for unused
    influences).
    """
    idx, w = top_k_weights(weights, k)
    w32 = w.astype(np.float32)
    w32[:, 0] = np.float32(1.0) - w32[:, 1:].sum(1, dtype=np.float32)  # exact float32 unit sums
    idx = np.where(w32 > 0, idx, 0)
    return idx, w32


def bind_heads(avatar: Avatar) -> np.ndarray:
    """Canonical bone heads (J, 3) in our axes: the rest heads moved by the rest -> canonical transforms."""
    a = avatar.canonical_transforms
    return np.einsum("jik,jk->ji", a[:, :3, :3], avatar.rest_joints) + a[:, :3, 3]


def joint_local_transforms(avatar: Avatar, transforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame local node transforms in glTF axes.

    transforms: (T, J, 4, 4) canonical -> posed in our axes -> translations (T, J, 3) and
    unit quaternions (T, J, 4) as glTF's (x, y, z, w), sign-continuous over frames.
    """
    from gdna_cli.rotations import matrix_to_quaternion

    c = np.eye(4)
    c[:3, :3] = TO_GLTF
    heads = bind_heads(avatar) @ TO_GLTF.T  # (J, 3) glTF axes
    g = np.broadcast_to(np.eye(4), (len(heads), 4, 4)).copy()
    g[:, :3, 3] = heads
    m = c @ transforms @ c.T  # (T, J, 4, 4) glTF axes
    glob = m @ g
    parents = np.array(avatar.parents)
    parent_glob = np.where((parents < 0)[None, :, None, None], np.eye(4), glob[:, np.maximum(parents, 0)])
    local = np.linalg.solve(parent_glob, glob)  # (M_p G_p)^-1 M_j G_j
    quat = matrix_to_quaternion(torch.from_numpy(local[..., :3, :3])).numpy()  # (w, x, y, z)
    for t in range(1, len(quat)):
        flip = (quat[t] * quat[t - 1]).sum(-1) < 0
        quat[t, flip] *= -1
    return local[..., :3, 3], np.concatenate([quat[..., 1:], quat[..., :1]], -1)


class _Buffer:
    """Accumulates 4-byte-aligned buffer views and their accessors."""

    def __init__(self):
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, component: int, kind: str, *, target: int | None = None, minmax: bool = False) -> int:
        raw = np.ascontiguousarray(array).tobytes()
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        self.data += raw + b"\0" * (-len(raw) % 4)
        acc = {"bufferView": len(self.views) - 1, "componentType": component, "count": int(len(array)), "type": kind}
        if minmax:
            flat = np.asarray(array).reshape(len(array), -1)
            acc["min"] = [float(x) for x in flat.min(0)]
            acc["max"] = [float(x) for x in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def glb_document(avatar: Avatar, rotvec: np.ndarray | None = None, transl: np.ndarray | None = None,
                 fps: float = 30.0, name: str = "avatar") -> tuple[dict, bytes]:
    """The glTF JSON document and its binary buffer.

    rotvec: (T, J, 3), transl: (T, 3) in the pose-file convention, or None for the bind pose only.
    """
    buf = _Buffer()
    j = avatar.num_bones
    pos = (avatar.vertices.astype(np.float64) @ TO_GLTF.T).astype(np.float32)
    nrm = avatar.normals.astype(np.float64) @ TO_GLTF.T
    nrm = (nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32)
    joint_idx, joint_w = top_weights(avatar.weights)
    attributes = {
        "POSITION": buf.add(pos, _FLOAT, "VEC3", target=_ARRAY_BUFFER, minmax=True),
        "NORMAL": buf.add(nrm, _FLOAT, "VEC3", target=_ARRAY_BUFFER),
        "JOINTS_0": buf.add(joint_idx.astype(np.uint8 if j < 256 else np.uint16), _UBYTE if j < 256 else _USHORT, "VEC4",
                            target=_ARRAY_BUFFER),
        "WEIGHTS_0": buf.add(joint_w, _FLOAT, "VEC4", target=_ARRAY_BUFFER),
    }
    indices = buf.add(avatar.faces.astype(np.uint32).reshape(-1), _UINT, "SCALAR", target=_ELEMENT_ARRAY_BUFFER)

    heads = bind_heads(avatar) @ TO_GLTF.T  # (J, 3) glTF axes
    ibm = np.broadcast_to(np.eye(4), (j, 4, 4)).copy()
    ibm[:, :3, 3] = -heads
    ibm_acc = buf.add(ibm.transpose(0, 2, 1).astype(np.float32).reshape(j, 16), _FLOAT, "MAT4")  # column-major

    joint_node0 = 1  # node 0 is the skinned mesh
    nodes: list[dict] = [{"name": name, "mesh": 0, "skin": 0}]
    for b in range(j):
        p = avatar.parents[b]
        offset = heads[b] - (heads[p] if p >= 0 else 0.0)
        nodes.append({"name": avatar.bone_names[b], "translation": [float(x) for x in offset]})
    for b in range(j):
        children = [joint_node0 + c for c in range(j) if avatar.parents[c] == b]
        if children:
            nodes[joint_node0 + b]["children"] = children
    roots = [joint_node0 + b for b in range(j) if avatar.parents[b] < 0]
    doc: dict = {
        "asset": {"version": "2.0", "generator": f"gdna-cli {__version__}"},
        "scene": 0,
        "scenes": [{"name": name, "nodes": [0, *roots]}],
        "nodes": nodes,
        "meshes": [{"name": name, "primitives": [{"attributes": attributes, "indices": indices, "mode": _TRIANGLES}]}],
        "skins": [{"name": f"{avatar.rig} rig", "joints": [joint_node0 + b for b in range(j)],
                   "inverseBindMatrices": ibm_acc, "skeleton": roots[0]}],
        "extras": {"gdna": {"rig": avatar.rig, "model_id": avatar.model_id, "betas": avatar.betas.tolist(),
                            "units": "m; glTF axes (Y up, front +Z)"}},
    }
    if rotvec is not None:
        transforms = pose_transforms(avatar, rotvec, transl)
        trans, quat = joint_local_transforms(avatar, transforms)
        times = (np.arange(len(rotvec)) / fps).astype(np.float32)
        time_acc = buf.add(times, _FLOAT, "SCALAR", minmax=True)
        samplers, channels = [], []
        for b in range(j):
            for path, values, kind in (("translation", trans[:, b], "VEC3"), ("rotation", quat[:, b], "VEC4")):
                out = buf.add(values.astype(np.float32), _FLOAT, kind)
                samplers.append({"input": time_acc, "output": out, "interpolation": "LINEAR"})
                channels.append({"sampler": len(samplers) - 1, "target": {"node": joint_node0 + b, "path": path}})
        doc["animations"] = [{"name": "pose", "samplers": samplers, "channels": channels}]
    doc["accessors"] = buf.accessors
    doc["bufferViews"] = buf.views
    doc["buffers"] = [{"byteLength": len(buf.data)}]
    return doc, bytes(buf.data)


def glb_bytes(doc: dict, binary: bytes) -> bytes:
    """Pack a document and its buffer as GLB: header, JSON chunk (space-padded), BIN chunk (zero-padded)."""
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join([
        struct.pack("<III", _GLB_MAGIC, _GLB_VERSION, total),
        struct.pack("<II", len(text), _CHUNK_JSON), text,
        struct.pack("<II", len(binary), _CHUNK_BIN), binary,
    ])


def write_glb(path: Path | str, avatar: Avatar, rotvec: np.ndarray | None = None, transl: np.ndarray | None = None,
              fps: float = 30.0) -> Path:
    """Write the avatar (and a pose sequence as an animation) as a .glb file, atomically."""
    path = Path(path)
    doc, binary = glb_document(avatar, rotvec, transl, fps, name=path.stem)
    data = glb_bytes(doc, binary)
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)
    return path


def read_glb(path: Path | str) -> tuple[dict, bytes]:
    """Unpack a GLB written by :func:`write_glb` -> (document, binary buffer). For tests and checks."""
    data = Path(path).read_bytes()
    magic, version, total = struct.unpack_from("<III", data)
    if magic != _GLB_MAGIC or version != _GLB_VERSION or total != len(data):
        raise ValueError(f"{path}: not a glTF 2.0 binary")
    jlen, _ = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20:20 + jlen])
    blen, _ = struct.unpack_from("<II", data, 20 + jlen)
    return doc, data[28 + jlen:28 + jlen + blen]


def accessor_array(doc: dict, binary: bytes, index: int) -> np.ndarray:
    """The data of one accessor as (count, components) (tests)."""
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = {_FLOAT: np.float32, _UINT: np.uint32, _USHORT: np.uint16, _UBYTE: np.uint8}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc["type"]]
    return np.frombuffer(binary, dtype, count=acc["count"] * width, offset=view["byteOffset"]).reshape(acc["count"], width)
