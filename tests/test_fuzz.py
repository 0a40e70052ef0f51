"""Seeded mutation fuzzing of every reader of user files (issue 20).

Each valid file is mutated (byte flips, truncation, inserted junk, and for .npz archives key
deletion, dtype and shape changes, NaN and huge values) and read again. The only outcomes
allowed are a valid result or the project's own error type (:class:`GdnaError`): never another
exception. CI runs ``FAST_CASES`` per reader; ``-m slow`` runs ``SLOW_CASES`` (about 10k in all).
"""

from __future__ import annotations

import io
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from gdna_cli.errors import GdnaError

FAST_CASES = 40
SLOW_CASES = 1120


# --------------------------------------------------------------------------------------
# Mutations
# --------------------------------------------------------------------------------------


def mutate_bytes(data: bytes, rng: np.random.Generator) -> bytes:
    """One of: flip bytes, truncate, insert junk, duplicate a slice, zero a run."""
    b = bytearray(data)
    kind = rng.integers(5)
    if kind == 0:  # flip 1-8 random bytes
        for i in rng.integers(0, len(b), rng.integers(1, 9)):
            b[i] ^= int(rng.integers(1, 256))
    elif kind == 1:  # truncate
        b = b[: int(rng.integers(0, len(b)))]
    elif kind == 2:  # insert junk
        at = int(rng.integers(0, len(b) + 1))
        b[at:at] = rng.bytes(int(rng.integers(1, 64)))
    elif kind == 3:  # duplicate a slice
        a = int(rng.integers(0, len(b)))
        b[a:a] = b[a : a + int(rng.integers(1, 256))]
    else:  # zero a run
        a = int(rng.integers(0, len(b)))
        b[a : a + int(rng.integers(1, 64))] = bytes(min(len(b) - a, 64))[: len(b[a : a + 64])]
    return bytes(b)


def mutate_npz(data: bytes, rng: np.random.Generator) -> bytes:
    """A structured change of one member of an .npz: deleted, retyped, reshaped, NaN, huge, or bytes-mutated."""
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    key = sorted(arrays)[int(rng.integers(len(arrays)))]
    kind = rng.integers(6)
    a = arrays[key]
    if kind == 0:
        del arrays[key]
    elif kind == 1:
        arrays[key] = a.astype([np.int8, np.complex64, np.bool_, np.float16, "U3"][int(rng.integers(5))])
    elif kind == 2:
        arrays[key] = a.reshape(-1)[: max(a.size - 1, 0)] if a.size else np.zeros(3)
    elif kind == 3 and a.dtype.kind == "f":
        flat = a.astype(np.float64).reshape(-1).copy()
        flat[int(rng.integers(flat.size))] = np.nan
        arrays[key] = flat.reshape(a.shape).astype(a.dtype)
    elif kind == 4 and a.dtype.kind in "fiu":
        arrays[key] = (a.astype(np.float64) * 1e30).astype(np.float32)
    else:
        return mutate_bytes(data, rng)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def mutate_text(text: str, rng: np.random.Generator) -> str:
    """Byte mutation of text, decoded back leniently (readers of text files see any characters)."""
    return mutate_bytes(text.encode(), rng).decode("utf-8", errors="replace")


# --------------------------------------------------------------------------------------
# Valid files and their readers
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def corpus(tmp_path_factory, body, dev_model_file):
    """name -> (valid bytes, reader(path), mutator). Each reader returns normally or raises GdnaError."""
    import torch

    from gdna_cli.config import load_config
    from gdna_cli.fit.scan import load_scan
    from gdna_cli.formats.avatar import body_avatar, read_avatar, write_avatar
    from gdna_cli.formats.bvh import pose_to_bvh, read_bvh
    from gdna_cli.formats.meshes import read_mesh, write_mesh
    from gdna_cli.formats.modelfile import load_model_file
    from gdna_cli.formats.params import ScanParams, read_params, write_params
    from gdna_cli.formats.poses import load_pose, read_pose_npz, validate_pose, write_pose_npz
    from gdna_cli.train.checkpoints import CHECKPOINT_VERSION, load_checkpoint

    root = tmp_path_factory.mktemp("fuzz_corpus")
    rest = body.rest(body.neutral_betas())
    verts, faces = rest.vertices[0].numpy(), body.faces.numpy()
    small = write_mesh(root / "body.ply", verts, faces)
    avatar = write_avatar(root / "avatar.ply", body_avatar(body))
    walk = load_pose("walk").frames("0:3")
    pose = write_pose_npz(root / "pose.npz", walk)
    bvh = pose_to_bvh(walk, root / "pose.bvh")
    params = write_params(root / "params.npz", ScanParams("cmu_mb", np.full(6, 0.5, np.float32),
                                                         np.zeros((body.num_bones, 3), np.float32), np.zeros(3, np.float32)))
    toml = root / "config.toml"
    toml.write_text('preset = "cpu-small"\n[model]\noccupancy_activation = "softplus"\n[train]\nmax_steps = 10\n')
    net = torch.nn.Linear(3, 2)
    ckpt = root / "checkpoint.pt"
    torch.save({"kind": "gdna-checkpoint", "version": CHECKPOINT_VERSION, "config": {}, "model": net.state_dict(),
                "optimizer": torch.optim.Adam(net.parameters()).state_dict(), "step": 1, "epoch": 0, "position": 0,
                "seconds": 0.1, "ids": ["a"], "rng": {"torch": torch.get_rng_state(), "warp": torch.get_rng_state()}},
               ckpt)

    def pose_reader(p):
        validate_pose(read_pose_npz(p), rig="cmu_mb", bone_names=body.bone_names)

    return {
        "avatar": (avatar.read_bytes(), read_avatar, mutate_bytes),
        "pose npz": (pose.read_bytes(), pose_reader, mutate_npz),
        "bvh": (bvh.read_bytes(), read_bvh, lambda d, r: mutate_text(d.decode(), r).encode()),
        "mesh": (small.read_bytes(), read_mesh, mutate_bytes),
        "scan": (small.read_bytes(), load_scan, mutate_bytes),
        "model file": (Path(dev_model_file).read_bytes(), load_model_file, mutate_bytes),
        "checkpoint": (ckpt.read_bytes(), load_checkpoint, mutate_bytes),
        "params": (params.read_bytes(), lambda p: read_params(p, rig="cmu_mb", num_bones=body.num_bones), mutate_npz),
        "config toml": (toml.read_bytes(), lambda p: load_config(str(p)), lambda d, r: mutate_text(d.decode(), r).encode()),
    }


SUFFIX = {"avatar": ".ply", "pose npz": ".npz", "bvh": ".bvh", "mesh": ".ply", "scan": ".ply", "model file": ".pt",
          "checkpoint": ".pt", "params": ".npz", "config toml": ".toml"}


def fuzz(name: str, valid: bytes, reader: Callable, mutator: Callable, cases: int, folder: Path, seed: int) -> dict:
    """Run ``cases`` mutations of one reader; returns counts and the first crashes (exception type, case)."""
    rng = np.random.default_rng([seed, len(name)])
    counts = {"valid": 0, "refused": 0, "crashed": 0}
    crashes = []
    path = folder / f"case{SUFFIX[name]}"
    for case in range(cases):
        try:
            data = mutator(valid, rng)
        except (ValueError, zipfile.BadZipFile, OSError):  # a structured mutation that cannot apply: mutate bytes
            data = mutate_bytes(valid, rng)
        path.write_bytes(data)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                reader(path)
            counts["valid"] += 1
        except GdnaError:
            counts["refused"] += 1
        except Exception as exc:  # noqa: BLE001 - exactly what the fuzzer looks for
            counts["crashed"] += 1
            crashes.append(f"case {case}: {type(exc).__name__}: {str(exc)[:120]}")
    return {**counts, "crashes": crashes[:5]}


READERS = list(SUFFIX)


@pytest.mark.parametrize("name", READERS)
def test_fuzz_readers_fast(corpus, tmp_path, name):
    valid, reader, mutator = corpus[name]
    reader_ok = tmp_path / f"ok{SUFFIX[name]}"
    reader_ok.write_bytes(valid)
    reader(reader_ok)  # the unmutated file is valid
    result = fuzz(name, valid, reader, mutator, FAST_CASES, tmp_path, seed=0)
    print(f"fuzz {name}: {result}")
    assert result["crashed"] == 0, result["crashes"]
    assert result["refused"] > 0  # the mutations do reach the checks


@pytest.mark.slow
@pytest.mark.parametrize("name", READERS)
def test_fuzz_readers_long(corpus, tmp_path, name):
    valid, reader, mutator = corpus[name]
    result = fuzz(name, valid, reader, mutator, SLOW_CASES, tmp_path, seed=1)
    print(f"fuzz {name}: {result}")
    assert result["crashed"] == 0, result["crashes"]
