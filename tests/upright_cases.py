"""Scans made from the body model for the up decision of registration (issue 18, "Registration
that stays upright"): the kinds of character mesh that ended upside down or sideways, each in
the six axis orientations.

Kinds:
- ``t-pose``: arms horizontal in bulky sleeves (the arm span 1.08 x the height, and the arm
  axis the longest principal axis of the surface), in 20 separate parts (split by
  the dominant skinning bone, the faces that straddle two parts dropped: not watertight),
  decimated to about 3k faces, in centimetres;
- ``clothed-lowpoly``: clothes as offsets along the normals (jacket, trousers, hair), in 10
  separate parts (head, upper and lower limbs, torso), decimated to about 1k faces, in metres;
- ``a-pose-head``: the full-resolution rest A-pose with the head (and upper neck) a separate
  part moved 3 cm up and 1.5 cm forward, in millimetres.

Everything is built from the body model (no downloaded assets); decimation is vertex
clustering on a grid, within each part so parts stay apart.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

KINDS = ("t-pose", "clothed-lowpoly", "a-pose-head")
UPS = ("x", "-x", "y", "-y", "z", "-z")

# Parts by dominant bone. Fine: 20 parts (a game character's separate meshes); coarse: 10.
_FINE = {
    "head": ("Head",), "upper-neck": ("Neck1",), "neck": ("Neck",), "chest": ("Spine1", "LeftShoulder", "RightShoulder"),
    "belly": ("LowerBack", "Spine"), "hips": ("Hips", "LHipJoint", "RHipJoint"),
    "l-upperarm": ("LeftArm",), "l-forearm": ("LeftForeArm",),
    "l-hand": ("LeftHand", "LThumb", "LeftFingerBase", "LeftHandFinger1"),
    "r-upperarm": ("RightArm",), "r-forearm": ("RightForeArm",),
    "r-hand": ("RightHand", "RThumb", "RightFingerBase", "RightHandFinger1"),
    "l-thigh": ("LeftUpLeg",), "l-shin": ("LeftLeg",), "l-foot": ("LeftFoot",), "l-toe": ("LeftToeBase",),
    "r-thigh": ("RightUpLeg",), "r-shin": ("RightLeg",), "r-foot": ("RightFoot",), "r-toe": ("RightToeBase",),
}
_COARSE = {
    "head": ("Neck1", "Head"),
    "torso": ("Hips", "LHipJoint", "RHipJoint", "LowerBack", "Spine", "Spine1", "Neck", "LeftShoulder",
              "RightShoulder"),
    "l-upperarm": ("LeftArm",), "l-lowerarm": ("LeftForeArm", "LeftHand", "LThumb", "LeftFingerBase", "LeftHandFinger1"),
    "r-upperarm": ("RightArm",),
    "r-lowerarm": ("RightForeArm", "RightHand", "RThumb", "RightFingerBase", "RightHandFinger1"),
    "l-thigh": ("LeftUpLeg",), "l-lowerleg": ("LeftLeg", "LeftFoot", "LeftToeBase"),
    "r-thigh": ("RightUpLeg",), "r-lowerleg": ("RightLeg", "RightFoot", "RightToeBase"),
}
_SLEEVE = 0.06
# Clothes as offsets along the normals (metres) per coarse part: a jacket, trousers, hair.
_CLOTHES = {"torso": 0.035, "l-upperarm": 0.03, "r-upperarm": 0.03, "l-lowerarm": 0.012, "r-lowerarm": 0.012,
            "l-thigh": 0.03, "r-thigh": 0.03, "l-lowerleg": 0.02, "r-lowerleg": 0.02, "head": 0.015}


@dataclasses.dataclass
class Case:
    """A scan: vertices (V, 3) in its own frame and units, faces (F, 3), the true up (3,) in that
    frame, and the body's part labels per face (for the record)."""

    kind: str
    up_axis: str
    vertices: np.ndarray
    faces: np.ndarray
    true_up: np.ndarray
    parts: int

    @property
    def name(self) -> str:
        return f"{self.kind}-up{self.up_axis}"


def dominant_bone(body) -> np.ndarray:
    """(V,) index of each vertex's largest skinning weight."""
    return body.skinning_weights.argmax(1).numpy()


def part_labels(body, groups: dict[str, tuple[str, ...]]) -> tuple[np.ndarray, list[str]]:
    """(V,) part index per vertex from its dominant bone, and the part names."""
    names = list(groups)
    of_bone = np.full(body.num_bones, -1)
    for i, n in enumerate(names):
        for bone in groups[n]:
            of_bone[body.bone_index(bone)] = i
    labels = of_bone[dominant_bone(body)]
    assert (labels >= 0).all(), "every bone belongs to a part"
    return labels, names


def split_parts(faces: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Faces whose three corners lie in one part, and that part per face (straddling faces dropped)."""
    fl = labels[faces]
    keep = (fl[:, 0] == fl[:, 1]) & (fl[:, 1] == fl[:, 2])
    return faces[keep], fl[keep, 0]


def cluster_decimate(v: np.ndarray, f: np.ndarray, face_part: np.ndarray, cell: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex clustering on a grid of the given cell size, within each part: each part's
    vertices in one cell merge to their mean; degenerate and repeated faces dropped."""
    vpart = np.full(len(v), -1)
    vpart[f.ravel()] = np.repeat(face_part, 3)  # a vertex's part (the faces left are within one part)
    used = np.unique(f)
    cells = np.floor((v[used] - v.min(0)) / cell).astype(np.int64)
    keys = np.concatenate([vpart[used][:, None], cells], 1)
    _, cluster = np.unique(keys, axis=0, return_inverse=True)
    cluster = cluster.ravel()
    remap = np.full(len(v), -1)
    remap[used] = cluster
    nv = cluster.max() + 1
    new_v = np.zeros((nv, 3))
    np.add.at(new_v, cluster, v[used])
    new_v /= np.bincount(cluster, minlength=nv)[:, None]
    nf = remap[f]
    ok = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
    nf, fp = nf[ok], face_part[ok]
    _, first = np.unique(np.sort(nf, 1), axis=0, return_index=True)
    first = np.sort(first)
    return new_v, nf[first], fp[first]


def decimate_to(v, f, face_part, target_faces: int):
    """Cluster-decimate to about target_faces (bisection on the cell size)."""
    lo, hi = 0.002, 0.3
    best = None
    for _ in range(25):
        mid = (lo * hi) ** 0.5
        out = cluster_decimate(v, f, face_part, mid)
        if best is None or abs(len(out[1]) - target_faces) < abs(len(best[1]) - target_faces):
            best = out
        if len(out[1]) > target_faces:
            lo = mid
        else:
            hi = mid
        if abs(len(out[1]) - target_faces) < 0.05 * target_faces:
            break
    return best


def orientation(up: str, turn_deg: float) -> np.ndarray:
    """(3, 3) R taking the body frame (Z up, facing -Y) to a scan frame whose up is the axis
    ``up``, turned about it by turn_deg (the facing)."""
    from gdna_cli.fit.command import normalising_rotation

    front = "y" if up[-1] != "y" else "x"
    p = normalising_rotation(up, front)  # scan -> body; its transpose: body -> scan
    c, s = np.cos(np.radians(turn_deg)), np.sin(np.radians(turn_deg))
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return p.T @ rz


# The kinds' shapes and poses (betas; bends as bone -> rotation vector, world-aligned axes).
_CLOTHED_BETAS = [0.3, 0.6, 0.5, 0.6, 0.5, 0.5]
_CLOTHED_BENDS = {"LeftArm": (0.0, 0.5, 0.0), "RightArm": (0.0, -0.5, 0.0), "LeftUpLeg": (-0.2, 0.0, 0.0),
                  "LeftLeg": (0.3, 0.0, 0.0)}  # arms lowered, the left leg a little forward and bent
_A_POSE_BETAS = [0.7, 0.5, 0.5, 0.5, 0.5, 0.5]
_HEAD_SHIFT = np.array([0.0, -0.015, 0.03])  # the separate head: 3 cm up, 1.5 cm forward


def posed_body(body, kind: str) -> np.ndarray:
    """The kind's naked posed body (V, 3) in the body frame (metres, Z up, facing -Y)."""
    rotvec = torch.zeros(1, body.num_bones, 3)
    betas = [0.5] * 6
    if kind == "t-pose":
        from gdna_cli.formats.poses import load_pose

        rotvec[0] = torch.as_tensor(np.asarray(load_pose("t-pose", bone_names=body.bone_names).rotvec[0]))
        rotvec[0, 0] = 0.0
    elif kind == "clothed-lowpoly":
        betas = _CLOTHED_BETAS
        for bone, rv in _CLOTHED_BENDS.items():
            rotvec[0, body.bone_index(bone)] = torch.tensor(rv)
    elif kind == "a-pose-head":
        betas = _A_POSE_BETAS
    else:
        raise ValueError(kind)
    with torch.no_grad():
        return body.posed_vertices(torch.tensor([betas], dtype=torch.float32), rotvec)[0].double().numpy()


def base_mesh(body, kind: str) -> tuple[np.ndarray, np.ndarray, int, float]:
    """The kind's mesh in the body frame (metres, Z up): vertices, faces, its part count and
    the factor to its units (scan units per metre)."""
    from gdna_cli.geometry import vertex_normals

    faces = body.faces.numpy().astype(np.int64)
    v = posed_body(body, kind)
    if kind == "t-pose":
        labels, names = part_labels(body, _FINE)
        # Bulky sleeves (6 cm): with them the arm axis is the longest principal axis of the
        # surface (the arm span is 1.08 x the height), as on the game character of the issue.
        arms = np.isin(np.array(names)[labels], [n for n in names if n[2:] in ("upperarm", "forearm", "hand")])
        v = v + (_SLEEVE * arms)[:, None] * vertex_normals(v, faces)
        f, fp = split_parts(faces, labels)
        v, f, fp = decimate_to(v, f, fp, 3000)
        return v, f, len(np.unique(fp)), 100.0
    if kind == "clothed-lowpoly":
        labels, names = part_labels(body, _COARSE)
        offset = np.array([_CLOTHES.get(n, 0.0) for n in names])[labels]
        v = v + offset[:, None] * vertex_normals(v, faces)
        f, fp = split_parts(faces, labels)
        v, f, fp = decimate_to(v, f, fp, 1000)
        return v, f, len(np.unique(fp)), 1.0
    labels, names = part_labels(body, {"head": _COARSE["head"],
                                       "body": tuple(b for b in body.bone_names if b not in _COARSE["head"])})
    f, _ = split_parts(faces, labels)
    v = v + (labels == names.index("head"))[:, None] * _HEAD_SHIFT
    return v, f, 2, 1000.0


def make_case(body, kind: str, up: str, mesh=None) -> Case:
    """One of the 18 cases: the kind's mesh (``base_mesh``, or given) in the orientation ``up``,
    turned about it by an angle that differs per case (so the facing varies too), off the origin."""
    v, f, parts, factor = mesh if mesh is not None else base_mesh(body, kind)
    i = UPS.index(up)
    rot = orientation(up, 35.0 + 70.0 * i + 20.0 * KINDS.index(kind))
    scan = factor * (v @ rot.T + np.array([0.3, -0.2, 0.5]))
    used = np.unique(f)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return Case(kind, up, scan[used], remap[f], rot @ np.array([0.0, 0.0, 1.0]), parts)


def fitted_up(body, body_vertices: np.ndarray) -> np.ndarray:
    """Unit head-minus-feet direction of fitted body vertices (V, 3) (any frame)."""
    dom = dominant_bone(body)
    head = np.isin(dom, [body.bone_index("Head")])
    feet = np.isin(dom, [body.bone_index(b) for b in ("LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase")])
    d = body_vertices[head].mean(0) - body_vertices[feet].mean(0)
    return d / np.linalg.norm(d)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))
