"""Import gdna GLB files into Blender (the `bpy` module) and report what arrived.

Usage: python tools/blender_import_check.py FILE.glb [FILE.glb ...]
Needs `pip install bpy` (Blender as a Python module, not a gdna-cli dependency) in a Python that
matches the bpy wheel. For each file it prints the armature's bone count and root, the skinned
mesh's vertex count, vertex groups and armature modifier, and the animation's frame range; it
exits 1 unless every file has an armature that deforms a mesh whose vertices all carry weights.
The bone count is checked against --bones when given. With --dump-frames 0,12 --dump-to DIR,
the armature-deformed vertices of each mesh at those animation frames (the scene at the file's
--fps) are saved as DIR/<mesh>_frame_0012.npy (Z up, metres), to compare with `gdna repose`.
"""

from __future__ import annotations

import argparse
import sys


def check(path: str, bones: int | None, fps: int, dump_frames: list[int], dump_to: str | None) -> list[str]:
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.scene.render.fps = fps  # keyframe times map to frames at this rate
    bpy.ops.import_scene.gltf(filepath=path)
    problems = []
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    # The importer adds a bone-shape icosphere in a "glTF_not_exported" collection: not part of the file.
    meshes = [o for o in bpy.data.objects if o.type == "MESH"
              and not any(c.name.startswith("glTF_not_exported") for c in o.users_collection)]
    if len(arms) != 1:
        return [f"{len(arms)} armatures"]
    arm = arms[0]
    n_bones = len(arm.data.bones)
    roots = [b.name for b in arm.data.bones if b.parent is None]
    print(f"{path}: armature {arm.name!r}: {n_bones} bones, root {roots}")
    if bones is not None and n_bones != bones:
        problems.append(f"{n_bones} bones, expected {bones}")
    for m in meshes:
        mods = [md for md in m.modifiers if md.type == "ARMATURE" and md.object == arm]
        groups = {g.index for g in m.vertex_groups}
        unweighted = sum(1 for v in m.data.vertices if not any(g.group in groups and g.weight > 0 for g in v.groups))
        print(f"  mesh {m.name!r}: {len(m.data.vertices)} vertices, {len(m.data.polygons)} faces, "
              f"{len(m.vertex_groups)} vertex groups, armature modifier: {bool(mods)}, unweighted vertices: {unweighted}")
        if not mods:
            problems.append(f"mesh {m.name} is not deformed by the armature")
        if unweighted:
            problems.append(f"mesh {m.name}: {unweighted} vertices without weights")
    if not meshes:
        problems.append("no mesh")
    for action in bpy.data.actions:
        start, end = action.frame_range
        print(f"  animation {action.name!r}: frames {start:g}-{end:g}")
    if dump_to:
        import os

        import numpy as np

        for frame in dump_frames:
            bpy.context.scene.frame_set(frame)
            graph = bpy.context.evaluated_depsgraph_get()
            for m in meshes:
                ev = m.evaluated_get(graph)
                mesh = ev.to_mesh()
                co = np.array([ev.matrix_world @ v.co for v in mesh.vertices], np.float64)
                ev.to_mesh_clear()
                np.save(os.path.join(dump_to, f"{m.name}_frame_{frame:04d}.npy"), co)
    return problems


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+")
    ap.add_argument("--bones", type=int, default=None)
    ap.add_argument("--fps", type=int, default=30, help="scene frame rate (gdna writes 30 fps)")
    ap.add_argument("--dump-frames", default="", help="comma-separated animation frames to save")
    ap.add_argument("--dump-to", default=None, help="folder for the saved frames")
    args = ap.parse_args()
    frames = [int(f) for f in args.dump_frames.split(",") if f.strip()]
    failed = False
    for path in args.files:
        problems = check(path, args.bones, args.fps, frames, args.dump_to)
        for p in problems:
            print(f"  PROBLEM: {p}")
        failed |= bool(problems)
    print("all imported with their armatures" if not failed else "some files failed")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
