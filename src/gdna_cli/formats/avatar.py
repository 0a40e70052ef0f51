"""The avatar file (a rigged canonical mesh as binary PLY), linear blend skinning reposing, posed mesh output.

An avatar file is a binary little-endian PLY that any mesh viewer opens (docs/formats.md):

- ``element vertex V`` with float32 ``x y z`` (canonical positions), ``nx ny nz`` (unit normals)
  and ``weight_00`` ... ``weight_{J-1}``: the skinning weight of every bone, in the order of
  the metadata's ``bone_names`` (all bones, not a top-k: lossless, so reposing is exact);
- ``element face F`` with ``list uchar int vertex_indices`` (triangles, outward);
- the metadata as JSON split over ``comment gdna-avatar <chunk>`` lines (short lines, so that
  readers with line-length limits still open the file): ``kind``, ``format_version``, ``rig``,
  ``bone_names`` (J,), ``parents`` (J,), ``rest_joints`` (J, 3), ``canonical_transforms``
  (J, 4, 4), ``betas`` (6,), ``z_shape``, ``z_detail``, ``model_id``, ``provenance`` and (version 2 on)
  ``normals``: "coarse" (the occupancy gradient) or "detail" (the model's detail network at ``z_detail``:
  ``nx ny nz`` are then the detailed normals, which renders, the GLB and reposing use).

Version 1 files (before the detail network) still load, as "coarse".

Reposing needs only the file: with a pose's bone transforms ``A_t`` (rest -> posed, from
:func:`gdna_cli.body.forward_kinematics` over the stored rest joints and parents) and the
stored rest -> canonical transforms ``A_c``, a canonical vertex ``x`` with weights ``w`` goes to
``sum_j w_j A_t,j A_c,j^-1 x``. An avatar in the rest pose stores identity ``A_c``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from gdna_cli.errors import GdnaError
from gdna_cli.fileio import atomic_output
from gdna_cli.formats.ply import BASE_PROPS, FACE_DTYPE, face_block, ply_header

AVATAR_KIND = "gdna-avatar"
AVATAR_FORMAT_VERSION = 2  # 2: the ``normals`` entry (detailed normals)
READABLE_AVATAR_VERSIONS = (1, 2)
# What an avatar's vertex normals are (the metadata's ``normals``).
NORMALS_COARSE = "coarse"  # the occupancy gradient (or the mesh's)
NORMALS_DETAIL = "detail"  # the detail network's
NORMALS_SOURCES = (NORMALS_COARSE, NORMALS_DETAIL)
META_TAG = "comment gdna-avatar "
# Characters of metadata JSON per comment line: far below the 1024-character line buffers of
# common PLY readers (RPly, used by Open3D).
META_CHUNK = 200
# A PLY header longer than this is not one we wrote (ours: ~100 lines for a 31-bone rig).
MAX_HEADER_BYTES = 1 << 20
# Weight rows must sum to one within this (float32 storage of normalised weights).
WEIGHT_SUM_TOL = 1e-3
# Stored normals must be unit length within this.
NORMAL_NORM_TOL = 1e-3


class AvatarError(GdnaError):
    """An avatar file that cannot be used."""


@dataclasses.dataclass
class Avatar:
    """A rigged canonical mesh.

    vertices: (V, 3) float32 canonical positions; faces: (F, 3) int64; normals: (V, 3) float32 unit;
    weights: (V, J) float32 rows summing to 1; rest_joints: (J, 3) float64 bone heads in the rest
    pose; canonical_transforms: (J, 4, 4) float64 rest -> canonical bone transforms; betas: (6,);
    z_shape, z_detail: (Z,) latent codes (empty for avatars not sampled from a model); normals_source: what the
    normals are (NORMALS_SOURCES).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    rig: str
    bone_names: tuple[str, ...]
    parents: tuple[int, ...]
    rest_joints: np.ndarray
    canonical_transforms: np.ndarray
    betas: np.ndarray
    z_shape: np.ndarray
    z_detail: np.ndarray
    model_id: str
    provenance: dict = dataclasses.field(default_factory=dict)
    normals_source: str = NORMALS_COARSE

    @property
    def num_bones(self) -> int:
        return len(self.bone_names)

    def metadata(self) -> dict:
        return {
            "kind": AVATAR_KIND,
            "format_version": AVATAR_FORMAT_VERSION,
            "rig": self.rig,
            "bone_names": list(self.bone_names),
            "parents": [int(p) for p in self.parents],
            "rest_joints": np.asarray(self.rest_joints, np.float64).tolist(),
            "canonical_transforms": np.asarray(self.canonical_transforms, np.float64).tolist(),
            "betas": np.asarray(self.betas, np.float64).tolist(),
            "z_shape": np.asarray(self.z_shape, np.float64).tolist(),
            "z_detail": np.asarray(self.z_detail, np.float64).tolist(),
            "model_id": self.model_id,
            "provenance": self.provenance,
            "normals": self.normals_source,
            "units": "m, Z up, body facing -Y",
        }


# --------------------------------------------------------------------------------------
# Construction and checks
# --------------------------------------------------------------------------------------


def make_avatar(vertices, faces, normals, weights, *, bone_names, parents, rest_joints, canonical_transforms, betas,
                z_shape=(), z_detail=(), model_id: str = "", rig: str | None = None, provenance: dict | None = None,
                name: str = "avatar", normals_source: str = NORMALS_COARSE) -> Avatar:
    """Build and validate an :class:`Avatar` from array-likes (shapes as in the class)."""
    from gdna_cli.body import RIG

    avatar = Avatar(
        vertices=np.ascontiguousarray(vertices, np.float32),
        faces=np.ascontiguousarray(faces, np.int64),
        normals=np.ascontiguousarray(normals, np.float32),
        weights=np.ascontiguousarray(weights, np.float32),
        rig=rig or RIG,
        bone_names=tuple(str(b) for b in bone_names),
        parents=tuple(int(p) for p in parents),
        rest_joints=np.asarray(rest_joints, np.float64),
        canonical_transforms=np.asarray(canonical_transforms, np.float64),
        betas=np.asarray(betas, np.float64).reshape(-1),
        z_shape=np.asarray(z_shape, np.float64).reshape(-1),
        z_detail=np.asarray(z_detail, np.float64).reshape(-1),
        model_id=str(model_id),
        provenance=dict(provenance or {}),
        normals_source=str(normals_source),
    )
    check_avatar(avatar, name)
    return avatar


def check_avatar(avatar: Avatar, name: str = "avatar") -> None:
    """Raise :class:`AvatarError` (one line) unless every array has its shape and sane values."""
    from gdna_cli.body import check_betas

    v, f, j = avatar.vertices, avatar.faces, len(avatar.bone_names)
    _require(v.ndim == 2 and v.shape[1] == 3 and len(v) > 0, name, f"vertices must be (V, 3) with V > 0, got {v.shape}")
    _require(f.ndim == 2 and f.shape[1] == 3 and len(f) > 0, name, f"faces must be (F, 3) with F > 0, got {f.shape}")
    _require(f.min() >= 0 and f.max() < len(v), name, "face indices out of range")
    _require(avatar.normals.shape == v.shape, name, f"normals must be {v.shape}, got {avatar.normals.shape}")
    _require(avatar.weights.shape == (len(v), j), name, f"weights must be {(len(v), j)}, got {avatar.weights.shape}")
    _require(j > 0 and len(set(avatar.bone_names)) == j, name, "bone_names must be unique and non-empty")
    _require(len(avatar.parents) == j and avatar.parents[0] == -1 and all(0 <= p < i for i, p in enumerate(avatar.parents) if i),
             name, "parents must list -1 for the root and earlier bones for the others")
    _require(avatar.rest_joints.shape == (j, 3), name, f"rest_joints must be {(j, 3)}, got {avatar.rest_joints.shape}")
    _require(avatar.canonical_transforms.shape == (j, 4, 4), name,
             f"canonical_transforms must be {(j, 4, 4)}, got {avatar.canonical_transforms.shape}")
    for key in ("vertices", "normals", "weights", "rest_joints", "canonical_transforms", "z_shape", "z_detail"):
        _require(np.isfinite(getattr(avatar, key)).all(), name, f"{key} contains NaN or infinite values")
    _require(np.abs(np.linalg.norm(avatar.normals, axis=1) - 1).max() < NORMAL_NORM_TOL, name, "normals are not unit length")
    _require(avatar.normals_source in NORMALS_SOURCES, name,
             f"normals {avatar.normals_source!r}: must be {' or '.join(NORMALS_SOURCES)}")
    _require(avatar.weights.min() >= 0 and np.abs(avatar.weights.sum(1) - 1).max() < WEIGHT_SUM_TOL, name,
             "skinning weights must be non-negative and sum to 1 per vertex")
    bottom = avatar.canonical_transforms[:, 3]
    _require(np.allclose(bottom, [0, 0, 0, 1]), name, "canonical_transforms are not affine 4x4 matrices")
    try:
        check_betas(avatar.betas, name=f"{name}: betas")
    except GdnaError as exc:
        raise AvatarError(str(exc)) from None


def _require(ok: bool, name: str, message: str) -> None:
    if not ok:
        raise AvatarError(f"{name}: {message}")


# --------------------------------------------------------------------------------------
# PLY read / write
# --------------------------------------------------------------------------------------


def weight_property(j: int) -> str:
    return f"weight_{j:02d}"


def write_avatar(path: Path | str, avatar: Avatar) -> Path:
    """Write an avatar file atomically (temp file + rename)."""
    path = Path(path)
    check_avatar(avatar, str(path))
    header = ply_header(
        len(avatar.vertices), len(avatar.faces), BASE_PROPS + tuple(weight_property(j) for j in range(avatar.num_bones)),
        comments=_meta_comments(avatar.metadata()),
    )
    vertex_block = np.concatenate([avatar.vertices, avatar.normals, avatar.weights], axis=1).astype("<f4")
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(vertex_block.tobytes())
            fh.write(face_block(avatar.faces))
    return path


def read_avatar(path: Path | str) -> Avatar:
    """Read and validate an avatar file; one-line :class:`AvatarError` for anything else."""
    path = Path(path)
    name = str(path)
    if path.is_dir():
        raise AvatarError(f"{name}: is a folder, expected an avatar .ply file")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise AvatarError(f"{name}: no such avatar file") from None
    except OSError as exc:
        raise AvatarError(f"{name}: cannot read ({exc.strerror})") from None
    header, body = _split_header(data, name)
    lines = header.split("\n")
    meta_text = "".join(ln[len(META_TAG):] for ln in lines if ln.startswith(META_TAG))
    if not meta_text:
        raise AvatarError(f"{name}: a PLY mesh but not a gdna avatar file (no gdna-avatar metadata)")
    try:
        meta = json.loads(meta_text)
    except json.JSONDecodeError:
        raise AvatarError(f"{name}: damaged avatar metadata (not valid JSON)") from None
    if not isinstance(meta, dict) or meta.get("kind") != AVATAR_KIND:
        raise AvatarError(f"{name}: not a gdna avatar file "
                          f"(metadata kind {meta.get('kind') if isinstance(meta, dict) else None!r})")
    if meta.get("format_version") not in READABLE_AVATAR_VERSIONS:
        raise AvatarError(f"{name}: avatar format version {meta.get('format_version')!r}; this gdna-cli reads version "
                          f"{' or '.join(str(v) for v in READABLE_AVATAR_VERSIONS)}")
    if "format binary_little_endian 1.0" not in lines:
        raise AvatarError(f"{name}: not a binary little-endian PLY (re-saved by another program?)")
    try:
        bone_names = tuple(str(b) for b in meta["bone_names"])
        elements = _parse_elements(lines, name)
        want_props = list(BASE_PROPS) + [weight_property(j) for j in range(len(bone_names))]
        (vname, nv, vprops), (fname, nf, fprops) = elements
        if vname != "vertex" or fname != "face" or vprops != [("float", p) for p in want_props] or fprops != [
            ("list uchar int", "vertex_indices")]:
            raise AvatarError(f"{name}: unexpected PLY layout for a {len(bone_names)}-bone avatar")
        vbytes = nv * len(want_props) * 4
        fbytes = nf * FACE_DTYPE.itemsize
        if len(body) < vbytes + fbytes:
            raise AvatarError(f"{name}: truncated ({len(body)} of {vbytes + fbytes} data bytes)")
        if len(body) > vbytes + fbytes:
            raise AvatarError(f"{name}: {len(body) - vbytes - fbytes} unexpected bytes after the mesh data")
        block = np.frombuffer(body, "<f4", count=nv * len(want_props)).reshape(nv, len(want_props))
        faces = np.frombuffer(body, FACE_DTYPE, count=nf, offset=vbytes)
        if nf and not (faces["n"] == 3).all():
            raise AvatarError(f"{name}: faces must be triangles")
        return make_avatar(
            block[:, :3], faces["i"], block[:, 3:6], block[:, 6:],
            bone_names=bone_names, parents=meta["parents"], rest_joints=meta["rest_joints"],
            canonical_transforms=meta["canonical_transforms"], betas=meta["betas"], z_shape=meta.get("z_shape", []),
            z_detail=meta.get("z_detail", []), model_id=meta.get("model_id", ""), rig=str(meta["rig"]),
            provenance=meta.get("provenance") or {}, name=name,
            normals_source=meta.get("normals", NORMALS_COARSE) if meta["format_version"] >= 2 else NORMALS_COARSE,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise AvatarError(f"{name}: damaged avatar metadata "
                          f"({type(exc).__name__}: {str(exc).splitlines()[0][:80] if str(exc) else ''})") from None


def _split_header(data: bytes, name: str) -> tuple[str, bytes]:
    if not data.startswith(b"ply\n") and not data.startswith(b"ply\r\n"):
        raise AvatarError(f"{name}: not a PLY file")
    end = data.find(b"end_header\n", 0, MAX_HEADER_BYTES)
    if end < 0:
        raise AvatarError(f"{name}: not a complete PLY file (no end_header)")
    try:
        header = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise AvatarError(f"{name}: PLY header is not ASCII") from None
    return header.replace("\r\n", "\n"), data[end + len(b"end_header\n"):]


def _parse_elements(lines: list[str], name: str) -> list[tuple[str, int, list[tuple[str, str]]]]:
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for ln in lines:
        words = ln.split()
        if not words:
            continue
        if words[0] == "element" and len(words) == 3:
            if not words[2].isdigit():
                raise AvatarError(f"{name}: bad PLY element count {words[2]!r}")
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise AvatarError(f"{name}: PLY property before any element")
            elements[-1][2].append((" ".join(words[1:-1]), words[-1]))
    if len(elements) != 2:
        raise AvatarError(f"{name}: expected a vertex and a face element, found {len(elements)} elements")
    return elements


def _meta_comments(meta: dict) -> list[str]:
    text = json.dumps(meta, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    return [META_TAG + text[i:i + META_CHUNK] for i in range(0, len(text), META_CHUNK)]


# --------------------------------------------------------------------------------------
# Reposing
# --------------------------------------------------------------------------------------


def check_avatar_rig(avatar: Avatar, name: str = "avatar") -> None:
    """Reposing needs gdna-cli's rig: an avatar that claims another one is named in one line (AvatarError)."""
    from gdna_cli.body import RIG

    if avatar.rig != RIG:
        raise AvatarError(f"{name}: made for rig {avatar.rig!r}, but gdna-cli's poses use rig {RIG!r}")


def check_pose_for(avatar: Avatar, seq, name: str = "pose") -> None:
    """A pose sequence must be for the avatar's rig and bones; one-line GdnaError otherwise."""
    from gdna_cli.formats.poses import validate_pose

    validate_pose(seq, rig=avatar.rig, bone_names=avatar.bone_names, name=name)


def pose_transforms(avatar: Avatar, rotvec: np.ndarray, transl: np.ndarray) -> np.ndarray:
    """Canonical -> posed bone transforms from the file alone (no body model).

    rotvec: (T, J, 3) axis-angle in the pose-file convention; transl: (T, 3) -> (T, J, 4, 4) float64,
    A_t,j A_c,j^-1.
    """
    from gdna_cli.body import forward_kinematics

    rv = torch.as_tensor(np.asarray(rotvec), dtype=torch.float64)
    tr = torch.as_tensor(np.asarray(transl), dtype=torch.float64)
    joints = torch.as_tensor(avatar.rest_joints, dtype=torch.float64).expand(rv.shape[0], -1, -1)
    posed = forward_kinematics(rv, tr, joints, avatar.parents)  # (T, J, 4, 4) rest -> posed
    inv_canonical = torch.linalg.inv(torch.as_tensor(avatar.canonical_transforms, dtype=torch.float64))
    return (posed @ inv_canonical).numpy()


def skin(vertices: torch.Tensor, normals: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor
         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear blend skinning of points and normals for many frames at once (:func:`gdna_cli.skinning.skin_frames`).

    vertices, normals: (V, 3); weights: (V, J); transforms: (T, J, 4, 4) -> posed (T, V, 3), unit normals (T, V, 3).
    Normals turn with the blended linear part (re-normalised), as is usual for LBS.
    """
    from gdna_cli.skinning import skin_frames

    return skin_frames(vertices, normals, weights, transforms.to(weights.dtype))


def _reposed_chunks(avatar: Avatar, rotvec: np.ndarray, transl: np.ndarray, chunk: int | None, out
                    ) -> Iterator[tuple[int, torch.Tensor, torch.Tensor]]:
    """(first frame, positions (k, V, 3), normals (k, V, 3)) per chunk of frames; out(start, k) gives the two
    tensors to write into (None: fresh ones)."""
    from gdna_cli.skinning import frames_per_chunk, homogeneous_pairs, skin_frames

    transforms = torch.from_numpy(pose_transforms(avatar, rotvec, transl)).float()
    v = torch.from_numpy(avatar.vertices)
    n = torch.from_numpy(avatar.normals)
    w = torch.from_numpy(avatar.weights)
    pairs = homogeneous_pairs(v, n)
    step = chunk or frames_per_chunk(len(v))
    for s in range(0, len(transforms), step):
        part = transforms[s:s + step]
        pos, nrm = skin_frames(v, n, w, part, pairs=pairs, out=out(s, len(part)) if out is not None else None)
        yield s, pos, nrm


def iter_reposed(avatar: Avatar, rotvec: np.ndarray, transl: np.ndarray, chunk: int | None = None,
                 reuse: bool = False) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Posed (vertices (V, 3), normals (V, 3)) float32 per frame, computed in chunks of frames.

    rotvec: (T, J, 3); transl: (T, 3). ``chunk``: frames per chunk (None:
    :func:`gdna_cli.skinning.frames_per_chunk`). With ``reuse`` every chunk is written into the same memory, so a
    frame's arrays hold only until the next chunk is computed: for a consumer that writes each frame out at once
    (``gdna repose``), which then saves the page faults of fresh memory.
    """
    from gdna_cli.skinning import frames_per_chunk

    step = chunk or frames_per_chunk(len(avatar.vertices))
    buffers: list[torch.Tensor] = []

    def out(_start: int, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        if not buffers:
            buffers.extend(torch.empty(2, step, len(avatar.vertices), 3).unbind(0))
        return buffers[0][:k], buffers[1][:k]

    for _s, pos, nrm in _reposed_chunks(avatar, rotvec, transl, step, out if reuse else None):
        pos, nrm = pos.numpy(), nrm.numpy()
        for i in range(len(pos)):
            yield pos[i], nrm[i]


def repose(avatar: Avatar, rotvec: np.ndarray, transl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All frames at once: rotvec (T, J, 3), transl (T, 3) -> vertices (T, V, 3), normals (T, V, 3) float32."""
    t, v = len(rotvec), len(avatar.vertices)
    verts, normals = torch.empty(t, v, 3), torch.empty(t, v, 3)
    for _ in _reposed_chunks(avatar, rotvec, transl, None, lambda s, k: (verts[s:s + k], normals[s:s + k])):
        pass
    return verts.numpy(), normals.numpy()


# --------------------------------------------------------------------------------------
# Avatars of the naked body model (tests, benchmarks, a reference for the learned ones)
# --------------------------------------------------------------------------------------


def body_avatar(body, betas=None, *, canonical: bool = False) -> Avatar:
    """The naked body model as an avatar: its rest (or canonical) mesh with the body's own skinning weights.

    In the rest pose (default) the stored canonical transforms are the identity, so reposing
    reproduces :meth:`gdna_cli.body.BodyModel.posed_vertices` exactly.
    """
    from gdna_cli.body import anny_version, check_betas
    from gdna_cli.geometry import vertex_normals

    betas = check_betas(body.neutral_betas()[0] if betas is None else betas)
    with torch.no_grad():
        rest = body.rest(betas)
        joints = rest.joints
        a_c = body.canonical_transforms(joints) if canonical else torch.eye(4).expand(1, body.num_bones, 4, 4)
        verts = body.canonical_vertices(betas) if canonical else rest.vertices
    v = verts[0].numpy().astype(np.float64)
    f = body.faces.numpy()
    return make_avatar(
        v, f, vertex_normals(v, f), body.skinning_weights.numpy(), bone_names=body.bone_names, parents=body.parents,
        rest_joints=joints[0].numpy(), canonical_transforms=a_c[0].numpy(), betas=betas[0].numpy(),
        model_id=f"body-model anny {anny_version()}",
        provenance={"source": "body model", "pose": "canonical" if canonical else "rest"},
    )
