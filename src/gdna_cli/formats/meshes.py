"""Plain mesh files: posed mesh output (binary PLY or OBJ) and any mesh input trimesh reads.

Avatar files are meshes too: :func:`read_mesh` returns their stored normals.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gdna_cli.errors import GdnaError
from gdna_cli.fileio import atomic_output
from gdna_cli.formats.avatar import META_TAG, read_avatar
from gdna_cli.formats.conventions import TO_GLTF
from gdna_cli.formats.ply import BASE_PROPS, face_block, ply_header

MESH_FORMATS = ("ply", "obj")


def write_mesh(path: Path | str, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> Path:
    """Write a plain mesh atomically as binary PLY or OBJ (by suffix). vertices, normals: (V, 3); faces: (F, 3)."""
    path = Path(path)
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in MESH_FORMATS:
        raise GdnaError(f"{path}: mesh output must end in .ply or .obj")
    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.int64)
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as fh:
            if suffix == "ply":
                props = BASE_PROPS if normals is not None else BASE_PROPS[:3]
                fh.write(ply_header(len(v), len(f), props))
                cols = [v] if normals is None else [v, np.asarray(normals, np.float32)]
                fh.write(np.concatenate(cols, 1).astype("<f4").tobytes())
                fh.write(face_block(f))
            else:
                fh.write(_obj_text(v, f, normals).encode("ascii"))
    return path


def _obj_text(v: np.ndarray, f: np.ndarray, normals: np.ndarray | None) -> str:
    parts = ["# gdna-cli mesh: metres, Z up, body facing -Y\n", _rows("v", v)]
    if normals is not None:
        parts.append(_rows("vn", np.asarray(normals, np.float32)))
        idx = (f + 1).astype(str)
        parts.append("".join(f"f {a}//{a} {b}//{b} {c}//{c}\n" for a, b, c in idx))
    else:
        parts.append("".join(f"f {a} {b} {c}\n" for a, b, c in (f + 1)))
    return "".join(parts)


def _rows(tag: str, a: np.ndarray) -> str:
    return "".join(f"{tag} {x:.6g} {y:.6g} {z:.6g}\n" for x, y, z in a.tolist())


def read_mesh(path: Path | str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Any mesh file trimesh reads (avatar files included) -> vertices (V, 3), faces (F, 3), normals (V, 3) or None.

    Avatar files keep their stored normals; other meshes return None (the renderer computes them).
    glTF files are converted back to our axes and read in their bind pose (no animation).
    """
    path = Path(path)
    if path.is_dir():
        raise GdnaError(f"{path}: is a folder, expected a mesh file")
    if not path.is_file():
        raise GdnaError(f"{path}: no such mesh file")
    if path.suffix.lower() == ".ply":
        with path.open("rb") as fh:
            head = fh.read(4096)
        if META_TAG.encode() in head:
            avatar = read_avatar(path)
            return avatar.vertices, avatar.faces, avatar.normals
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise GdnaError(f"{path}: not a readable mesh ({type(exc).__name__})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise GdnaError(f"{path}: no triangles in this mesh file")
    vertices = np.asarray(mesh.vertices, np.float64)
    if not np.isfinite(vertices).all():
        raise GdnaError(f"{path}: {int((~np.isfinite(vertices).all(1)).sum())} vertices are NaN or infinite")
    if path.suffix.lower() in (".glb", ".gltf"):  # glTF is Y up, front +Z: back to Z up, front -Y (bind pose)
        vertices = vertices @ TO_GLTF
    return vertices.astype(np.float32), np.asarray(mesh.faces, np.int64), None
