"""The Python API (gdna_cli.api) gives what the CLI writes, on the tiny dev model; importing it stays light."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import run

import gdna_cli
from gdna_cli import api
from gdna_cli.errors import GdnaError

RESOLUTION = 32


@pytest.fixture(scope="module")
def model(dev_model_file):
    return api.load_model(dev_model_file, device="cpu")


@pytest.fixture(scope="module")
def cli_samples(dev_model_file, tmp_path_factory):
    """gdna sample --count 2 --seed 0 on the dev model (float32, CPU, no renders)."""
    out = tmp_path_factory.mktemp("cli_samples")
    code, text = run("sample", "--model", dev_model_file, "--count", 2, "--seed", 0, "--resolution", RESOLUTION,
                     "--out", out, "--no-render", "--no-bf16", "--device", "cpu")
    assert code == 0, text
    return out


@pytest.fixture(scope="module")
def avatars(model):
    return api.sample(model, count=2, seed=0, resolution=RESOLUTION, bf16=False)


def test_import_gdna_cli_and_the_api_does_not_import_torch():
    env = dict(os.environ, PYTHONPATH=str(Path(gdna_cli.__file__).parents[1]))
    code = ("import sys, gdna_cli; from gdna_cli import api; gdna_cli.sample; gdna_cli.load_model; "
            "assert 'torch' not in sys.modules, 'torch was imported'")
    subprocess.run([sys.executable, "-c", code], env=env, check=True)


def test_top_level_names_are_the_api_and_leave_the_submodules_alone():
    assert gdna_cli.sample is api.sample and gdna_cli.load_model is api.load_model and gdna_cli.repose is api.repose
    from gdna_cli import render

    assert render.__name__ == "gdna_cli.render" and gdna_cli.render is render  # the module, not api.render
    assert not hasattr(gdna_cli, "no_such_name")


def test_load_model(model, dev_model_file):
    assert model.path == Path(dev_model_file)
    assert model.rig == "cmu_mb" and len(model.bone_names) == 31
    assert model.model_id.startswith("model.pt sha256:") and model.device.type == "cpu"


def test_sample_gives_the_avatars_gdna_sample_writes(avatars, cli_samples, tmp_path):
    from gdna_cli.formats.avatar import Avatar, read_avatar, write_avatar

    assert len(avatars) == 2 and all(isinstance(a, Avatar) for a in avatars)
    assert avatars[0].vertices.shape != avatars[1].vertices.shape  # two people
    for k, avatar in enumerate(avatars):
        written = cli_samples / f"avatar_{k:03d}.ply"
        cli = read_avatar(written)
        for key in ("vertices", "faces", "normals", "weights", "betas", "z_shape", "z_detail"):
            assert np.array_equal(getattr(avatar, key), getattr(cli, key)), key
        assert avatar.provenance == cli.provenance and avatar.model_id == cli.model_id
        assert write_avatar(tmp_path / written.name, avatar).read_bytes() == written.read_bytes()


def test_sample_takes_betas_and_checks_its_input(model):
    (one,) = api.sample(model, count=1, seed=3, resolution=RESOLUTION, betas=[0.5, 0.5, 0.5, 0.5, 0.9, 0.5])
    assert one.betas[4] == pytest.approx(0.9) and one.provenance["seed"] == 3
    with pytest.raises(GdnaError, match="count 0"):
        api.sample(model, count=0)
    with pytest.raises(GdnaError, match="power of two"):
        api.sample(model, resolution=48)
    with pytest.raises(GdnaError, match="truncation"):
        api.sample(model, truncation=0)
    with pytest.raises(GdnaError, match=r"outside \[0, 1\]"):
        api.sample(model, betas=[0.5, 2, 0.5, 0.5, 0.5, 0.5])
    with pytest.raises(GdnaError, match="no such model file"):
        api.load_model("/nonexistent/model.pt")


def test_repose_gives_the_frames_gdna_repose_writes(avatars, cli_samples, tmp_path):
    from gdna_cli.formats.poses import load_pose

    posed = api.repose(avatars[0], "walk")
    v = len(avatars[0].vertices)
    assert posed.vertices.shape == posed.normals.shape == (32, v, 3) and len(posed) == 32
    assert posed.vertices.dtype == np.float32 and np.array_equal(posed.faces, avatars[0].faces)
    code, text = run("repose", cli_samples / "avatar_000.ply", "--pose", "walk", "--out", tmp_path, "--frames", "0:2")
    assert code == 0, text
    import trimesh

    frame0 = trimesh.load(tmp_path / "frame_0000.ply", process=False)
    assert np.array_equal(np.asarray(frame0.vertices, np.float32), posed.vertices[0])
    assert np.array_equal(np.asarray(frame0.faces), posed.faces)
    verts0, normals0 = posed[0]
    assert np.array_equal(verts0, posed.vertices[0]) and np.allclose(np.linalg.norm(normals0, axis=1), 1, atol=1e-5)
    # A file path and a PoseSequence give the same; frames slice as --frames does.
    again = api.repose(cli_samples / "avatar_000.ply", load_pose("walk"), frames="0:8:2")
    assert len(again) == 4 and np.array_equal(again.vertices[1], posed.vertices[2])
    with pytest.raises(GdnaError, match="unknown pose"):
        api.repose(avatars[0], "moonwalk")


def test_render_returns_images_of_the_requested_size(avatars, cli_samples, tmp_path):
    from PIL import Image

    front, back = api.render(avatars[0], views=2, size=48)
    assert front.shape == back.shape == (48, 48, 3) and front.dtype == np.uint8
    assert (front != front[0, 0]).any()  # a body in the picture
    assert len(api.render(api.repose(avatars[0], "walk", frames="0").mesh(0), views=[0, 90, 180], size=32)) == 3
    code, text = run("render", cli_samples / "avatar_001.ply", "--out", tmp_path, "--views", 1, "--size", 32)
    assert code == 0, text
    (image,) = api.render(cli_samples / "avatar_001.ply", views=1, size=32)
    assert np.array_equal(image, np.asarray(Image.open(tmp_path / "avatar_001.png").convert("RGB")))
    with pytest.raises(GdnaError, match="views 0"):
        api.render(avatars[0], views=0)


def test_fit_refuses_bad_scans_and_flags():
    with pytest.raises(GdnaError, match="no such scan file"):
        api.fit("scan.ply", body_only=False)
    with pytest.raises(GdnaError, match="only 10 points"):
        api.fit(np.random.default_rng(0).normal(size=(10, 3)))
    with pytest.raises(GdnaError, match="--units"):
        api.fit("scan.ply", units="furlong")


@pytest.mark.slow
def test_fit_registers_arrays_in_memory(body):
    """A naked body in centimetres, as arrays (fast fitting settings)."""
    import dataclasses

    from gdna_cli.fit.config import DEFAULT_STAGES, RegistrationConfig

    stages = tuple(dataclasses.replace(s, steps=s.steps // 2) for s in DEFAULT_STAGES)
    config = dataclasses.replace(RegistrationConfig(), stages=stages, start_poses=("a-pose",), library_starts=0)
    v = body.rest(body.neutral_betas()).vertices[0].numpy().astype(np.float64)
    reg = api.fit((100.0 * v, body.faces.numpy()), config=config, verbose=False)
    assert reg.metrics["units"] == "cm" and reg.metrics["up"] == "z"
    assert np.linalg.norm(reg.body_scan / 100.0 - v, axis=1).mean() < 0.03
