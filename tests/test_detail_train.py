"""The detail stage (train/detail.py): a smoke run on a tiny model, its caches, resume, the ablation, the command line."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from cli_helpers import assert_one_line_error, run
from ddp_helpers import run_two_ranks

from gdna_cli.config import DetailConfig
from gdna_cli.data.cache import SamplingConfig
from gdna_cli.data.synth import SynthConfig, synthesize
from gdna_cli.devmodels import TINY, BodyFit, fit_body_model
from gdna_cli.errors import GdnaError
from gdna_cli.formats.detailfile import load_detail_file
from gdna_cli.train.detail import CHECKPOINT_NAME, DetailNetworks, load_detail_checkpoint, train_detail

# A few steps of everything at toy sizes: 16 x 16 maps from 2 cached views of 32 x 32.
CFG = dataclasses.replace(
    TINY, name="detail-test",
    train=dataclasses.replace(TINY.train, log_every=1, checkpoint_seconds=1e9),
    sampling=SamplingConfig(near_count=2000, uniform_count=1000, surface_count=2000, views=2, view_size=32),
    detail=DetailConfig(normal_width=32, normal_depth=3, normal_skip=None, normal_encoding_frequencies=4,
                        normal_activation="relu", resolution=16, march_steps=48, disc_channels=(8, 16, 16),
                        surface_points=600, surface_per_step=200, r1_interval=2, batch_size=2, max_steps=6),
)


@pytest.fixture(scope="module")
def data(tmp_path_factory, body):
    out = tmp_path_factory.mktemp("detail") / "data"
    synthesize(out, subjects=1, poses_per_subject=2, seed=5, workers=1, config=SynthConfig(voxel=0.01), progress=False)
    (out / "dataset.json").unlink()  # both scans in train
    return out


@pytest.fixture(scope="module")
def coarse_model(data, body, tmp_path_factory):
    """A tiny stage-one model file for the scans of ``data`` (the real network, fitted briefly to their bodies)."""
    from gdna_cli.data.dataset import ScanDataset
    from gdna_cli.formats.modelfile import write_model_file

    dataset = ScanDataset(data, split="train", config=CFG.sampling, body=body, progress=False)
    model = fit_body_model(body, dataset.betas, CFG, BodyFit(steps=150, skinning_steps=150, points=2048, pool=20_000))
    path = tmp_path_factory.mktemp("coarse") / "model.pt"
    write_model_file(path, model, CFG, body.bone_names, dataset.betas, dataset.ids)
    return path


@pytest.fixture
def one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def log_of(run_dir):
    return [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def smoke(data, coarse_model, tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke") / "run"
    metrics = train_detail(data, out, CFG, coarse_model, progress=False)
    return out, metrics


def test_smoke_run_losses_are_finite_and_the_discriminator_learns(smoke, data, coarse_model):
    out, metrics = smoke
    log = log_of(out)
    assert [r["step"] for r in log] == list(range(1, 7))
    for record in log:
        for key in ("total", "normal", "gan", "latent", "d_loss", "d_real", "d_fake", "angle_deg"):
            assert np.isfinite(record[key]), (key, record)
    assert sum("r1" in r for r in log) == 3  # every r1_interval = 2 steps
    for name in ("checkpoint.pt", "detail.pt", "metrics.json", "loss.png", "log.jsonl", "preview.png"):
        assert (out / name).exists(), name
    assert len(list((out / "correspondences").glob("*.npz"))) == 2
    assert metrics["steps"] == 6 and metrics["adversarial"] is True
    assert 0 < metrics["train_angle_deg_coarse"] < 90 and 0 < metrics["train_angle_deg_detail"] < 120
    # the discriminator's output on a fixed map changed from its initial weights (same seed, same order of creation)
    torch.manual_seed(CFG.train.seed)
    DetailNetworks(CFG, 2)
    from gdna_cli.model.nets.discriminator import make_discriminator

    fresh, trained = make_discriminator(CFG.detail), make_discriminator(CFG.detail)
    trained.load_state_dict(load_detail_checkpoint(out / CHECKPOINT_NAME)["discriminator"])
    probe = torch.nn.functional.normalize(torch.randn(2, 3, 16, 16, generator=torch.Generator().manual_seed(0)), dim=1)
    with torch.no_grad():
        assert float((fresh(probe) - trained(probe)).abs().max()) > 1e-4
    detail = load_detail_file(out / "detail.pt")
    assert detail.z_detail.shape == (2, 64) and float(detail.z_detail.abs().sum()) > 0  # the codes moved off zero
    assert detail.train_ids == json.loads(json.dumps(detail.train_ids))


def test_the_run_writes_the_model_with_detail_and_it_samples_detailed_normals(smoke, coarse_model):
    """RUN/model.pt: the stage-one model with the (briefly) trained normal network, format version 3."""
    from gdna_cli import api
    from gdna_cli.fileio import file_sha256
    from gdna_cli.formats.modelfile import load_model_file

    out, _ = smoke
    mf = load_model_file(out / "model.pt")
    detail = load_detail_file(out / "detail.pt")
    assert mf.has_detail and mf.detail.coarse_model_sha256 == file_sha256(coarse_model) == detail.coarse_model_sha256
    assert torch.equal(mf.train_latents["z_detail"][[mf.train_ids.index(i) for i in detail.train_ids]], detail.z_detail)
    model = api.load_model(out / "model.pt", device="cpu")
    detailed = api.sample(model, count=1, seed=0, resolution=32)[0]
    coarse = api.sample(model, count=1, seed=0, resolution=32, detail=False)[0]
    np.testing.assert_array_equal(detailed.vertices, coarse.vertices)
    np.testing.assert_allclose(np.linalg.norm(detailed.normals, axis=1), 1.0, atol=1e-5)
    cos = (detailed.normals * coarse.normals).sum(1)
    assert detailed.normals_source == "detail" and float(np.abs(1 - cos).mean()) > 1e-4


def test_training_real_maps_sample_the_cache_as_real_maps_says(smoke, data, coarse_model, body):
    """real_maps "point": one cached pixel per ray (the preset's); "box": the block means of the runs before it. Both
    read the smoke run's correspondence cache (the rays do not depend on it)."""
    from gdna_cli.data.cache import npz_views
    from gdna_cli.data.dataset import ScanDataset
    from gdna_cli.fileio import file_sha256
    from gdna_cli.formats.modelfile import load_model_file
    from gdna_cli.train.correspondences import real_normal_maps
    from gdna_cli.train.detail import build_data

    out, _ = smoke
    core = load_model_file(coarse_model).model
    dataset = ScanDataset(data, split="train", config=CFG.sampling, body=body, progress=False)
    rows = list(range(dataset.num_scans))
    made = {}
    for mode in ("point", "box"):
        cfg = dataclasses.replace(CFG, detail=dataclasses.replace(CFG.detail, real_maps=mode))
        made[mode] = build_data(core, dataset, rows, body, cfg, out, file_sha256(coarse_model), torch.device("cpu"),
                                False, write=False)
    maps = np.asarray(npz_views(dataset.cache_paths[dataset.ids[0]])["normal_maps"])
    for mode, per_side, coverage in (("point", 1, "interior"), ("box", None, "length")):
        real, mask = real_normal_maps(maps, CFG.detail.resolution, per_side, coverage)
        assert torch.equal(made[mode].real[0], real) and torch.equal(made[mode].real_mask[0], mask)
    assert not torch.equal(made["point"].real, made["box"].real)
    assert all(torch.equal(a.pixel_index, b.pixel_index)
               for a, b in zip(made["point"].correspondences, made["box"].correspondences))


def test_correspondences_skin_back_onto_the_rays(smoke, data, coarse_model, body):
    """Each cached canonical pixel point, skinned forward by the frozen model, lies on its pixel's ray, and the
    coarse silhouettes overlap the scans' (the dev model is the naked body, the scans are clothed)."""
    from gdna_cli.data.cache import npz_views
    from gdna_cli.data.dataset import ScanDataset
    from gdna_cli.formats.modelfile import load_model_file
    from gdna_cli.model import deformer
    from gdna_cli.model.raycast import orthographic_rays
    from gdna_cli.train.correspondences import ScanCorrespondences, real_normal_maps, view_camera

    out, _ = smoke
    core = load_model_file(coarse_model).model
    dataset = ScanDataset(data, split="train", config=CFG.sampling, body=body, progress=False)
    rest = body.rest(dataset.betas)
    transforms = dataset.bone_transforms @ torch.linalg.inv(body.canonical_transforms(rest.joints))
    for s, scan in enumerate(dataset.ids):
        with np.load(out / "correspondences" / f"{scan}.npz") as f:
            c = ScanCorrespondences.from_arrays(f)
        arrays = npz_views(dataset.cache_paths[scan])
        real, real_mask = real_normal_maps(np.asarray(arrays["normal_maps"]), 16)
        offsets = c.view_offsets
        for v in range(2):
            rows = slice(int(offsets[v]), int(offsets[v + 1]))
            x = c.pixel_canonical[rows]
            subject = torch.zeros(len(x), dtype=torch.long)
            with torch.no_grad():
                weights_fn = core.weights_fn(dataset.betas[s:s + 1], core.z_shape.weight[s:s + 1])
                # the forward map of the model itself (the roots are refined on the skinning field), and that of the
                # skinning grid the search ran on (a root the refinement lost keeps the grid's)
                grid = deformer.build_skinning_grid(weights_fn, transforms[s:s + 1], core.box_min, core.box_max,
                                                    CFG.model.skinning_grid)
                maps = [deformer.blend_rows(weights_fn(x, subject), transforms[s:s + 1], subject),
                        deformer.grid_blended_fn(grid)(x, subject)]
            cam = view_camera(arrays["view_yaws_deg"][v], arrays["view_center"], float(arrays["view_half_extent"]), 16, "cpu")
            origins, dirs = orthographic_rays(cam, 1.0)
            o, dv = origins[c.pixel_index[rows]], dirs[c.pixel_index[rows]]
            field_off, grid_off = (torch.linalg.cross(deformer.apply_affine(b, x) - o, dv).norm(dim=-1) for b in maps)
            assert float(torch.minimum(field_off, grid_off).max()) < 1e-3  # Broyden's tolerance is 1e-4
            assert float((field_off < 1e-3).float().mean()) > 0.99
            mask = torch.zeros(256, dtype=torch.bool)
            mask[c.pixel_index[rows]] = True
            inter = float((mask.reshape(16, 16) & real_mask[v]).sum())
            union = float((mask.reshape(16, 16) | real_mask[v]).sum())
            assert inter / union > 0.5
        assert c.surface_valid.float().mean() > 0.9


@pytest.mark.parametrize("stop", ["max-steps", "signal"])
def test_resume_is_bit_exact(data, coarse_model, tmp_path, one_thread, monkeypatch, stop):
    """A run cut at --max-steps 2, or stopped by SIGTERM in step 2 (the step finishes, its checkpoint is written),
    resumes to the same weights and losses as an uninterrupted one."""
    import signal

    import gdna_cli.train.detail as detail
    from gdna_cli.errors import TrainingStopped

    full, part = tmp_path / "full", tmp_path / "part"
    train_detail(data, full, CFG, coarse_model, max_steps=4, progress=False)
    if stop == "max-steps":
        train_detail(data, part, CFG, coarse_model, max_steps=2, progress=False)
    else:
        step = detail.detail_step

        def signal_in_step_2(*args):
            losses = step(*args)
            if args[6] == 1:  # the 0-based step
                signal.raise_signal(signal.SIGTERM)
            return losses

        with monkeypatch.context() as patch:
            patch.setattr(detail, "detail_step", signal_in_step_2)
            with pytest.raises(TrainingStopped, match="stopped at step 2 of 4"):
                train_detail(data, part, CFG, coarse_model, max_steps=4, progress=False)
        assert not (part / "detail.pt").exists()
    assert load_detail_checkpoint(part / CHECKPOINT_NAME)["step"] == 2
    train_detail(data, part, CFG, coarse_model, max_steps=4, resume=True, progress=False)
    a, b = load_detail_checkpoint(full / CHECKPOINT_NAME), load_detail_checkpoint(part / CHECKPOINT_NAME)
    assert all(torch.equal(a["nets"][k], b["nets"][k]) for k in a["nets"])
    assert all(torch.equal(a["discriminator"][k], b["discriminator"][k]) for k in a["discriminator"])
    assert [r["total"] for r in log_of(full)] == [r["total"] for r in log_of(part)]


def test_max_scans_trains_on_a_fixed_draw_of_the_training_scans(data, coarse_model, tmp_path, one_thread):
    """detail.max_scans 1 of the 2 training scans: one z_detail, the same scan on every run; a checkpoint written
    before the field existed resumes (its runs used all scans, the default 0)."""
    from gdna_cli.train.checkpoints import save_checkpoint

    cfg = dataclasses.replace(CFG, detail=dataclasses.replace(CFG.detail, max_scans=1, batch_size=1))
    runs = [tmp_path / "a", tmp_path / "b"]
    for folder in runs:
        train_detail(data, folder, cfg, coarse_model, max_steps=2, progress=False)
    ids = [load_detail_checkpoint(folder / CHECKPOINT_NAME)["ids"] for folder in runs]
    assert len(ids[0]) == 1 and ids[0] == ids[1]
    written = load_detail_file(runs[0] / "detail.pt")
    assert written.z_detail.shape[0] == 1 and written.train_ids == ids[0]
    old = tmp_path / "old"
    train_detail(data, old, CFG, coarse_model, max_steps=2, progress=False)
    state = load_detail_checkpoint(old / CHECKPOINT_NAME)
    del state["config"]["detail"]["max_scans"]
    save_checkpoint(old / CHECKPOINT_NAME, state)
    train_detail(data, old, CFG, coarse_model, max_steps=3, resume=True, progress=False)
    assert load_detail_checkpoint(old / CHECKPOINT_NAME)["step"] == 3
    with pytest.raises(GdnaError, match="max_scans must be >= 0"):
        dataclasses.replace(CFG.detail, max_scans=-1)


def test_no_adversarial_trains_without_a_discriminator(data, coarse_model, tmp_path):
    """Also cpu-small's choices: a residual normal network (it starts at the coarse normals) on cached features."""
    cfg = dataclasses.replace(CFG, detail=dataclasses.replace(CFG.detail, adversarial=False, normal_mode="residual",
                                                                cache_features=True))
    metrics = train_detail(data, tmp_path / "run", cfg, coarse_model, max_steps=3, progress=False)
    log = log_of(tmp_path / "run")
    assert metrics["adversarial"] is False and all("d_loss" not in r and np.isfinite(r["normal"]) for r in log)
    assert load_detail_checkpoint(tmp_path / "run" / CHECKPOINT_NAME)["discriminator"] == {}
    assert abs(metrics["train_angle_deg_detail"] - metrics["train_angle_deg_coarse"]) < 5.0  # near its start


def test_bad_inputs(data, coarse_model, tmp_path, body):
    with pytest.raises(GdnaError, match="no such model file"):
        train_detail(data, tmp_path / "a", CFG, tmp_path / "missing.pt", progress=False)
    with pytest.raises(GdnaError, match="without a stage-one model.pt"):
        train_detail(data, tmp_path / "b", CFG, tmp_path, progress=False)
    with pytest.raises(GdnaError, match="no checkpoint"):
        train_detail(data, tmp_path / "c", CFG, coarse_model, resume=True, progress=False)
    with pytest.raises(GdnaError, match="holds the stage-one model.pt"):  # RUN/model.pt would be replaced
        train_detail(data, coarse_model.parent, CFG, coarse_model, progress=False)
    # a model trained on other scans
    from gdna_cli.formats.modelfile import write_model_file

    other = tmp_path / "other.pt"
    model = fit_body_model(body, torch.full((1, 6), 0.5), CFG, BodyFit(steps=1, skinning_steps=1, points=64, pool=500))
    write_model_file(other, model, CFG, body.bone_names, torch.full((1, 6), 0.5), ["someone-else"])
    with pytest.raises(GdnaError, match="was not trained on scan"):
        train_detail(data, tmp_path / "d", CFG, other, progress=False)
    assert not (tmp_path / "d").exists()


def test_cli_detail_stage_needs_a_model(data, tmp_path):
    code, out = run("train", data, "--out", tmp_path / "run", "--stage", "detail")
    assert_one_line_error(code, out, "--stage detail needs --model")
    code, out = run("train", data, "--out", tmp_path / "run", "--stage", "coarse", "--no-adversarial")
    assert_one_line_error(code, out, "--no-adversarial is for --stage detail or all")
    code, out = run("train", data, "--out", tmp_path / "run", "--stage", "detail", "--model", tmp_path / "nope.pt")
    assert_one_line_error(code, out, "no such model file")
    assert not (tmp_path / "run").exists()


def test_eval_detail_compares_coarse_and_detail_maps_with_the_real_ones(smoke, data, coarse_model, tmp_path):
    from gdna_cli.evaluate.detail_command import DetailEvalRequest, run_detail_eval

    out, _ = smoke
    doc = run_detail_eval(DetailEvalRequest(heldout=data, out=tmp_path / "eval", details=[out / "detail.pt"],
                                            model=coarse_model, views=2, resolution=32, patch=4), progress=False)
    assert [r["model"] for r in doc["rows"]] == ["coarse", "run (adversarial)"]
    for row in doc["rows"]:
        assert np.isfinite(row["spectrum_distance"]) and 0.0 <= row["two_sample_accuracy"] <= 1.0 and row["patches"] > 4
        # the stored curves (rings 1 .. patch/2) are the ones the distance was taken between
        curve, real = np.array(row["spectrum_curve"]), np.array(doc["real_spectrum_curve"])
        assert curve.shape == real.shape == (2,)
        assert np.sqrt(((curve - real) ** 2).mean()) == pytest.approx(row["spectrum_distance"], abs=1e-3)
    assert (tmp_path / "eval" / "detail.json").exists() and (tmp_path / "eval" / "contact_sheet.png").exists()
    # 16 px maps from the 32 px cache, 2 x 2 samples per pixel (rays and cached pixels alike; the maps themselves are
    # block_average's, tested in test_correspondences): too small for fully-foreground real patches, but rendered
    doc2 = run_detail_eval(DetailEvalRequest(heldout=data, out=tmp_path / "eval16", details=[out / "detail.pt"],
                                             model=coarse_model, views=2, resolution=16, patch=4, supersample=2,
                                             render=False), progress=False)
    assert doc2["supersample"] == 2 and doc2["resolution"] == 16
    assert [r["model"] for r in doc2["rows"]] == [r["model"] for r in doc["rows"]]
    assert all(r["patches"] > 0 for r in doc2["rows"])
    with pytest.raises(GdnaError, match="--supersample 4 must divide"):
        run_detail_eval(DetailEvalRequest(heldout=data, out=tmp_path / "e4", details=[], model=coarse_model, views=2,
                                          resolution=16, supersample=4, render=False), progress=False)
    code, text = run("eval", "detail", data, "--model", coarse_model, "--detail", tmp_path / "nope.pt", "--out",
                     tmp_path / "e2")
    assert_one_line_error(code, text, "no such detail file")


def test_cli_stage_all_runs_stage_one_then_the_detail_stage_in_run_detail(tmp_path, monkeypatch):
    import gdna_cli.train.detail as detail_module
    import gdna_cli.train.loop as loop_module

    calls = []
    monkeypatch.setattr(loop_module, "train", lambda data, out, cfg, **kw: calls.append(("coarse", out, kw["resume"])) or {})
    monkeypatch.setattr(detail_module, "train_detail",
                        lambda data, out, cfg, model, **kw: calls.append(("detail", out, model, cfg.detail.adversarial,
                                                                          kw["resume"])) or {})
    data = tmp_path / "data"
    data.mkdir()
    code, text = run("train", data, "--out", tmp_path / "run", "--stage", "all", "--no-adversarial")
    assert code == 0, text
    assert calls == [("coarse", tmp_path / "run", False),
                     ("detail", tmp_path / "run" / "detail", tmp_path / "run" / "model.pt", False, False)]
    calls.clear()
    (tmp_path / "run").mkdir()
    for name in ("model.pt", "metrics.json"):
        (tmp_path / "run" / name).write_text("")
    code, text = run("train", data, "--out", tmp_path / "run", "--stage", "all", "--resume")
    assert code == 0, text
    assert calls == [("detail", tmp_path / "run" / "detail", tmp_path / "run" / "model.pt", True, False)]  # stage one done


def test_two_process_ddp_detail_run_ends_with_identical_weights(data, coarse_model, tmp_path):
    """torchrun with 2 CPU processes (gloo): each rank takes half the batch, gradients are averaged, rank 0 writes."""
    from pathlib import Path

    worker = (f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
              "from test_detail_train import CFG\nfrom gdna_cli.train.detail import train_detail\n"
              "if __name__ == '__main__':\n"
              "    out = train_detail(Path(sys.argv[1]), Path(sys.argv[2]), CFG, Path(sys.argv[3]), max_steps=3, "
              "progress=False)\n")
    run_dir = tmp_path / "run"
    run_two_ranks(tmp_path, worker, [data, run_dir, coarse_model], port=29533, timeout=900)
    assert len(log_of(run_dir)) == 3 and (run_dir / "detail.pt").exists()


def test_a_stage_one_checkpoint_without_the_detail_table_still_resumes(tmp_path):
    """Checkpoints written before Config had its [detail] table resume; another stage-one config still does not."""
    from gdna_cli.config import CPU_SMALL
    from gdna_cli.train.checkpoints import checkpoint_state, open_run, save_checkpoint

    net = torch.nn.Linear(2, 2)
    opt = torch.optim.Adam(net.parameters())
    state = checkpoint_state(CPU_SMALL, net, opt, step=1, epoch=0, position=0, seconds=1.0, ids=["a"],
                             noise=torch.Generator())
    del state["config"]["detail"]
    save_checkpoint(tmp_path / "checkpoint.pt", state)
    assert open_run(tmp_path, CPU_SMALL, resume=True)["step"] == 1
    other = dataclasses.replace(CPU_SMALL, train=dataclasses.replace(CPU_SMALL.train, lr=1.0))
    with pytest.raises(GdnaError, match="another config"):
        open_run(tmp_path, other, resume=True)


def test_a_resume_may_change_the_length_of_the_schedule_and_says_so(tmp_path):
    """train.max_steps and train.lr_decay_steps may change on --resume (named by schedule_changes); nothing else may."""
    from gdna_cli.config import CPU_SMALL
    from gdna_cli.train.checkpoints import checkpoint_state, open_run, save_checkpoint, schedule_changes

    net = torch.nn.Linear(2, 2)
    state = checkpoint_state(CPU_SMALL, net, torch.optim.Adam(net.parameters()), step=3, epoch=0, position=0,
                             seconds=1.0, ids=["a"], noise=torch.Generator())
    save_checkpoint(tmp_path / "checkpoint.pt", state)
    assert schedule_changes(open_run(tmp_path, CPU_SMALL, resume=True), CPU_SMALL) == []
    shorter = dataclasses.replace(CPU_SMALL, train=dataclasses.replace(CPU_SMALL.train, max_steps=700,
                                                                       lr_decay_steps=600))
    resumed = open_run(tmp_path, shorter, resume=True)
    assert schedule_changes(resumed, shorter) == [
        f"train.max_steps {CPU_SMALL.train.max_steps} -> 700", f"train.lr_decay_steps {CPU_SMALL.train.lr_decay_steps} -> 600"]
    both = dataclasses.replace(shorter, train=dataclasses.replace(shorter.train, batch_size=2))
    with pytest.raises(GdnaError, match="only train.max_steps and train.lr_decay_steps may change"):
        open_run(tmp_path, both, resume=True)
