"""Rigged GLB export: the Khronos validator reports zero errors, and glTF skinning of the file reproduces our LBS."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from gdna_cli.formats.avatar import body_avatar, repose
from gdna_cli.formats.gltf import TO_GLTF, accessor_array, read_glb, top_weights, write_glb
from gdna_cli.formats.poses import load_pose

ROOT = Path(__file__).resolve().parents[1]
# Where `npm install --prefix .tools/gltf-validator gltf-validator` puts the Khronos validator
# (override with GLTF_VALIDATOR_DIR, the folder holding node_modules/).
VALIDATOR_DIR = Path(os.environ.get("GLTF_VALIDATOR_DIR", ROOT / ".tools" / "gltf-validator"))
_VALIDATE_JS = """
const fs = require('fs');
const validator = require('gltf-validator');
const data = new Uint8Array(fs.readFileSync(process.argv[1]));
validator.validateBytes(data, {maxIssues: 50}).then(
  (r) => { console.log(JSON.stringify(r.issues)); },
  (e) => { console.error(String(e)); process.exit(3); });
"""


def khronos_validate(path: Path) -> dict:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the Khronos glTF validator cannot run")
    if not (VALIDATOR_DIR / "node_modules" / "gltf-validator").is_dir():
        pytest.skip(f"gltf-validator not installed; run: npm install --prefix {VALIDATOR_DIR} gltf-validator")
    out = subprocess.run([node, "-e", _VALIDATE_JS, str(path)], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "NODE_PATH": str(VALIDATOR_DIR / "node_modules")})
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.fixture(scope="module")
def canon(body):
    return body_avatar(body, [0.7, 0.4, 0.5, 0.6, 0.5, 0.5], canonical=True)


def _node_globals(doc: dict, trs: dict[int, tuple[np.ndarray, np.ndarray]]) -> dict[int, np.ndarray]:
    """Global 4x4 of every joint node from translations and (x, y, z, w) rotations."""
    parent = {c: i for i, n in enumerate(doc["nodes"]) for c in n.get("children", [])}
    out: dict[int, np.ndarray] = {}

    def glob(i):
        if i not in out:
            t, q = trs[i]
            x, y, z, w = q
            r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                          [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                          [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
            m = np.eye(4)
            m[:3, :3], m[:3, 3] = r, t
            out[i] = glob(parent[i]) @ m if i in parent else m
        return out[i]

    for i in trs:
        glob(i)
    return out


def test_top_weights_sum_to_one_and_keep_the_largest(canon):
    idx, w = top_weights(canon.weights)
    assert idx.shape == w.shape == (len(canon.weights), 4)
    assert np.abs(w.sum(1, dtype=np.float32) - 1).max() <= 2e-7
    assert (np.diff(w, axis=1) <= 0).all()
    np.testing.assert_array_equal(idx[:, 0], canon.weights.argmax(1))


def test_animated_glb_passes_the_khronos_validator(canon, tmp_path):
    seq = load_pose("walk")
    path = write_glb(tmp_path / "walk.glb", canon, seq.rotvec, seq.transl, seq.fps)
    issues = khronos_validate(path)
    assert issues["numErrors"] == 0, issues["messages"]
    assert issues["numWarnings"] == 0, issues["messages"]


def test_static_glb_passes_the_khronos_validator(canon, tmp_path):
    issues = khronos_validate(write_glb(tmp_path / "a.glb", canon))
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


def test_gltf_skinning_of_the_file_reproduces_our_lbs(canon, tmp_path):
    seq = load_pose("walk")
    frames = [0, 9, 21]
    path = write_glb(tmp_path / "walk.glb", canon, seq.rotvec, seq.transl, seq.fps)
    doc, binary = read_glb(path)
    prim = doc["meshes"][0]["primitives"][0]
    pos = accessor_array(doc, binary, prim["attributes"]["POSITION"]).astype(np.float64)
    joints = accessor_array(doc, binary, prim["attributes"]["JOINTS_0"]).astype(np.int64)
    weights = accessor_array(doc, binary, prim["attributes"]["WEIGHTS_0"]).astype(np.float64)
    skin = doc["skins"][0]
    ibm = accessor_array(doc, binary, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    np.testing.assert_allclose(pos, canon.vertices @ TO_GLTF.T, atol=1e-6)  # Y up
    anim = doc["animations"][0]
    values = {}
    for ch in anim["channels"]:
        values[(ch["target"]["node"], ch["target"]["path"])] = accessor_array(doc, binary,
                                                                              anim["samplers"][ch["sampler"]]["output"])
    # The same top-4 weights through our LBS give the reference.
    idx, w4 = top_weights(canon.weights)
    dense = np.zeros_like(canon.weights)
    np.add.at(dense, (np.arange(len(dense))[:, None], idx), w4)  # unused slots point at joint 0 with weight 0
    ref_avatar = canon.__class__(**{**canon.__dict__, "weights": dense})
    ref, _ = repose(ref_avatar, seq.rotvec[frames], seq.transl[frames])
    for k, t in enumerate(frames):
        trs = {n: (values[(n, "translation")][t], values[(n, "rotation")][t]) for n in skin["joints"]}
        glob = _node_globals(doc, trs)
        mats = np.stack([glob[n] @ ibm[i] for i, n in enumerate(skin["joints"])])  # (J, 4, 4)
        blended = np.einsum("vk,vkij->vij", weights, mats[joints])
        posed = np.einsum("vij,vj->vi", blended[:, :3, :3], pos) + blended[:, :3, 3]
        assert np.abs(posed - ref[k] @ TO_GLTF.T).max() < 1e-4
    # Bind pose: the static node translations put every joint at its canonical head.
    static = {n: (np.array(doc["nodes"][n]["translation"]), np.array([0.0, 0, 0, 1])) for n in skin["joints"]}
    glob = _node_globals(doc, static)
    for i, n in enumerate(skin["joints"]):
        np.testing.assert_allclose(glob[n] @ ibm[i], np.eye(4), atol=1e-6)


def test_blender_style_hierarchy(canon, tmp_path):
    doc, _ = read_glb(write_glb(tmp_path / "a.glb", canon))
    names = [doc["nodes"][n]["name"] for n in doc["skins"][0]["joints"]]
    assert names == list(canon.bone_names)
    assert doc["scenes"][0]["nodes"][0] == 0 and "skin" in doc["nodes"][0]
    assert "animations" not in doc


def test_reading_a_glb_back_gives_the_bind_pose_in_our_axes(canon, tmp_path):
    from gdna_cli.formats.meshes import read_mesh

    v, f, _ = read_mesh(write_glb(tmp_path / "a.glb", canon))
    np.testing.assert_allclose(v, canon.vertices, atol=1e-6)
    np.testing.assert_array_equal(f, canon.faces)
