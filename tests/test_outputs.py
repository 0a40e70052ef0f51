"""Output sets (issue 20, items 1, 2 and 5): a full disk, a locked or foreign output folder, leftovers, the manifest.

Each run's files are staged in a hidden folder in OUT and moved into place whole; OUT/gdna-run.json records
what wrote them (fileio.output_set).
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_helpers import assert_one_line_error, run

LOCK_NAME = ".gdna.lock"  # fileio.LOCK_NAME, fileio.MANIFEST_NAME
MANIFEST_NAME = "gdna-run.json"


@pytest.fixture(scope="module")
def avatar_file(body, tmp_path_factory):
    from gdna_cli.formats.avatar import body_avatar, write_avatar

    return write_avatar(tmp_path_factory.mktemp("avatar") / "body.ply", body_avatar(body))


def sample_args(model, out, *extra):
    return ["sample", "--model", model, "--out", out, "--resolution", 32, "--no-render", *extra]


def visible(folder: Path) -> list[str]:
    """Every file under folder outside hidden entries, as posix paths relative to it."""
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                  if p.is_file() and not any(part.startswith(".") for part in p.relative_to(folder).parts))


def manifest(folder: Path) -> dict:
    return json.loads((folder / MANIFEST_NAME).read_text())


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def full_disk_on(monkeypatch, nth: int) -> None:
    """The nth atomic file write (and every later one) fails as on a full disk."""
    from gdna_cli import fileio

    enter = fileio.atomic_output.__enter__
    calls = {"n": 0}

    def failing_enter(self):
        calls["n"] += 1
        if calls["n"] >= nth:
            raise OSError(errno.ENOSPC, "No space left on device")
        return enter(self)

    monkeypatch.setattr(fileio.atomic_output, "__enter__", failing_enter)


# --------------------------------------------------------------------------------------
# A full disk: one line, exit 2, nothing of the run left
# --------------------------------------------------------------------------------------


def test_a_full_disk_during_repose_leaves_nothing(avatar_file, tmp_path, monkeypatch):
    full_disk_on(monkeypatch, 3)
    out = tmp_path / "many"
    code, text = run("repose", avatar_file, "--pose", "walk", "--out", out)
    assert_one_line_error(code, text, "no space left on the device")
    assert not out.exists()  # the folder this run created goes too


@pytest.mark.parametrize("nth", [1, 2])  # the .glb itself, then the manifest after it
def test_a_full_disk_during_glb_export_leaves_nothing(avatar_file, tmp_path, monkeypatch, nth):
    full_disk_on(monkeypatch, nth)
    out = tmp_path / "glb"
    code, text = run("repose", avatar_file, "--pose", "walk", "--format", "glb", "--out", out)
    assert_one_line_error(code, text, "no space left on the device")
    assert not out.exists()


def test_a_full_disk_during_sample_leaves_nothing_of_the_run(dev_model_file, tmp_path, monkeypatch):
    out = tmp_path / "s"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    full_disk_on(monkeypatch, 3)  # avatar_000.ply, avatar_000.obj, then avatar_001.ply fails
    code, text = run(*sample_args(dev_model_file, out, "--count", 3, "--format", "obj"))
    assert_one_line_error(code, text, "no space left")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]  # no avatar, no staging folder, no lock


# --------------------------------------------------------------------------------------
# Concurrent and repeated runs
# --------------------------------------------------------------------------------------


def test_a_live_lock_refuses_the_run(avatar_file, tmp_path):
    out = tmp_path / "w"
    out.mkdir()
    (out / LOCK_NAME).write_text(f"{os.getpid()}\n")  # a run that is still going: this process
    code, text = run("repose", avatar_file, "--pose", "walk", "--out", out)
    assert_one_line_error(code, text, f"another gdna run (pid {os.getpid()}) is writing here")
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # its lock is left alone, nothing written


def test_a_stale_lock_is_taken_over(avatar_file, tmp_path):
    import socket

    out = tmp_path / "w"
    out.mkdir()
    (out / LOCK_NAME).write_text(json.dumps({"pid": dead_pid(), "host": socket.gethostname()}))
    code, text = run("repose", avatar_file, "--pose", "walk", "--out", out, "--frames", "0:3")
    assert code == 0, text
    assert not (out / LOCK_NAME).exists()
    assert visible(out) == ["frame_0000.ply", "frame_0001.ply", "frame_0002.ply", MANIFEST_NAME]


def test_another_seed_into_the_same_folder_needs_overwrite(dev_model_file, tmp_path):
    out = tmp_path / "d"
    assert run(*sample_args(dev_model_file, out, "--count", 2, "--seed", 1))[0] == 0
    first = (out / "avatar_000.ply").read_bytes()
    code, text = run(*sample_args(dev_model_file, out, "--count", 1, "--seed", 2))
    assert_one_line_error(code, text, "--overwrite")
    assert (out / "avatar_000.ply").read_bytes() == first and (out / "avatar_001.ply").exists()  # untouched
    assert run(*sample_args(dev_model_file, out, "--count", 2, "--seed", 1))[0] == 0  # the same run again: fine
    assert (out / "avatar_000.ply").read_bytes() == first  # byte-identical
    code, text = run(*sample_args(dev_model_file, out, "--count", 1, "--seed", 2, "--overwrite"))
    assert code == 0, text
    assert visible(out) == ["avatar_000.ply", MANIFEST_NAME]  # seed 1's avatar_001 is gone
    assert (out / "avatar_000.ply").read_bytes() != first
    assert manifest(out)["settings"]["seed"] == 2


def test_a_t_pose_into_a_walk_folder_needs_overwrite_and_leaves_no_walk_frame(avatar_file, tmp_path):
    out = tmp_path / "w"
    assert run("repose", avatar_file, "--pose", "walk", "--out", out)[0] == 0
    assert len(visible(out)) == 33
    code, text = run("repose", avatar_file, "--pose", "t-pose", "--out", out)
    assert_one_line_error(code, text, "--overwrite")
    assert len(visible(out)) == 33
    code, text = run("repose", avatar_file, "--pose", "t-pose", "--out", out, "--overwrite")
    assert code == 0, text
    assert visible(out) == ["frame_0000.ply", MANIFEST_NAME]
    assert manifest(out)["settings"]["pose"] == "t-pose"


def test_files_of_no_run_that_would_be_overwritten_need_overwrite(avatar_file, tmp_path):
    out = tmp_path / "w"
    out.mkdir()
    (out / "frame_0001.ply").write_text("someone's file")
    code, text = run("repose", avatar_file, "--pose", "walk", "--out", out, "--frames", "0:2")
    assert_one_line_error(code, text, "frame_0001.ply is already there")
    assert visible(out) == ["frame_0001.ply"]
    assert run("repose", avatar_file, "--pose", "walk", "--out", out, "--frames", "0:2", "--overwrite")[0] == 0
    assert visible(out) == ["frame_0000.ply", "frame_0001.ply", MANIFEST_NAME]


def test_shards_of_one_run_share_a_folder_and_merge_the_manifest(dev_model_file, tmp_path):
    out = tmp_path / "s"
    for shard in ("0/2", "1/2"):
        code, text = run(*sample_args(dev_model_file, out, "--count", 3, "--seed", 4, "--shard", shard))
        assert code == 0, text
    doc = manifest(out)
    assert doc["files"] == ["avatar_000.ply", "avatar_001.ply", "avatar_002.ply"] and doc["shards"] == ["0/2", "1/2"]
    code, text = run(*sample_args(dev_model_file, out, "--count", 3, "--seed", 5, "--shard", "1/2"))
    assert_one_line_error(code, text, "another run")  # a shard of another run is another run


def test_a_render_with_other_settings_needs_overwrite(avatar_file, tmp_path):
    from gdna_cli import render

    try:
        render.select_platform()
    except render.RendererUnavailable as exc:
        pytest.skip(str(exc))
    out = tmp_path / "r"
    assert run("render", avatar_file, "--out", out, "--size", 32)[0] == 0
    assert_one_line_error(*run("render", avatar_file, "--out", out, "--size", 48), "--overwrite")
    code, text = run("render", avatar_file, "--out", out, "--size", 48, "--turntable", "--views", 2, "--overwrite")
    assert code == 0, text
    assert visible(out) == ["body.gif", MANIFEST_NAME]  # the old body.png went with its run


# --------------------------------------------------------------------------------------
# Leftovers and the manifest
# --------------------------------------------------------------------------------------


def test_leftovers_of_dead_runs_are_removed(avatar_file, tmp_path):
    import socket

    out = tmp_path / "w"
    (out / "sub").mkdir(parents=True)
    for p in (out / ".x.tmp", out / ".avatar_000.png.abc123.tmp", out / "sub" / ".frame_0003.ply.q.tmp"):
        p.write_bytes(b"half")
    staging = out / f".gdna-staging.{dead_pid()}.0badc0de.{socket.gethostname()}"
    staging.mkdir()
    (staging / "frame_0000.ply").write_bytes(b"half")
    code, text = run("repose", avatar_file, "--pose", "walk", "--out", out, "--frames", "0:1")
    assert code == 0, text
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == ["frame_0000.ply", MANIFEST_NAME, "sub"]


def test_the_manifest_lists_exactly_the_files_present(dev_model_file, tmp_path):
    out = tmp_path / "s"
    code, text = run(*sample_args(dev_model_file, out, "--count", 1, "--seed", 3, "--pose", "walk", "--format", "obj"))
    assert code == 0, text
    doc = manifest(out)
    assert doc["files"] == [p for p in visible(out) if p != MANIFEST_NAME]
    assert len(doc["files"]) == 33 and "avatar_000_walk/frame_0031.obj" in doc["files"]
    assert doc["command"] == "sample" and doc["gdna_cli_version"]
    s = doc["settings"]
    assert (s["seed"], s["count"], s["pose"], s["format"], s["resolution"]) == (3, 1, "walk", "obj", 32)
    assert s["model_id"].startswith("model.pt sha256:") and doc["model_path"] == str(Path(dev_model_file).resolve())


def test_a_killed_repose_leaves_no_visible_frame_and_the_next_run_cleans_up(avatar_file, tmp_path):
    out = tmp_path / "w"
    proc = subprocess.Popen([sys.executable, "-c", "from gdna_cli.cli import main; main()", "repose",
                             str(avatar_file), "--pose", "walk", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None and not list(out.rglob("frame_0002.ply")):
            time.sleep(0.01)
        ended = proc.poll() is not None
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    if ended:
        pytest.skip("the run ended before it could be killed")
    assert visible(out) == []  # only the hidden staging folder and the stale lock
    assert (out / LOCK_NAME).exists() and list(out.glob(".gdna-staging.*"))
    code, text = run("repose", avatar_file, "--pose", "walk", "--out", out, "--frames", "0:2")
    assert code == 0, text
    assert sorted(p.name for p in out.iterdir()) == ["frame_0000.ply", "frame_0001.ply", MANIFEST_NAME]
