"""Stage-one training: a short smoke run whose loss falls, bit-exact resume, the run's files, bad input."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from ddp_helpers import run_two_ranks

from gdna_cli.config import CPU_SMALL, Config, ConfigError, load_config
from gdna_cli.data.cache import SamplingConfig
from gdna_cli.data.outfits import OutfitConfig
from gdna_cli.data.synth import SynthConfig, synthesize
from gdna_cli.errors import GdnaError
from gdna_cli.model.targets import PriorSampling
from gdna_cli.train.checkpoints import load_checkpoint
from gdna_cli.train.loop import train

TINY = dataclasses.replace(
    CPU_SMALL,
    name="tiny-test",
    model=dataclasses.replace(CPU_SMALL.model, generator_channels=(16, 8, 8), generator_base=(4, 1, 4), occupancy_width=32,
                              occupancy_depth=3, skinning_width=32, skinning_depth=2, warp_width=16, warp_depth=2,
                              skinning_grid=(16, 4, 16), init_bones=("Hips", "LeftUpLeg", "RightUpLeg", "LeftArm", "RightArm")),
    train=dataclasses.replace(CPU_SMALL.train, batch_size=2, lr=3e-3, lr_grid=1e-2, weight_average_decay=0.0, max_steps=40,
                              lr_decay_steps=40, aux_steps=10, skinning_warmup_steps=20,
                              occupancy_warmup_steps=20, skinning_prior=PriorSampling(count=2000, occupancy_count=2000),
                              log_every=1, eval_points=2000, checkpoint_seconds=1e9),
    sampling=SamplingConfig(near_count=4000, uniform_count=2000, surface_count=500, views=0, near_per_step=500,
                            uniform_per_step=100),
)


@pytest.fixture(scope="module")
def data(tmp_path_factory, body):
    out = tmp_path_factory.mktemp("train") / "data"
    synthesize(out, subjects=2, poses_per_subject=2, seed=3, workers=1, config=SynthConfig(voxel=0.01), progress=False)
    (out / "dataset.json").unlink()  # every scan its own subject, all in train
    return out


def losses(run):
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def one_scan(tmp_path_factory, body):
    out = tmp_path_factory.mktemp("train1") / "data"
    # A plain outfit: the smoke run checks that training learns, not how hard a long coat or a dress is in 80 steps
    # (with the default mix this seed draws one whose posed IoU is 0.51 after 80 steps).
    plain = OutfitConfig(tops=(("t-shirt", 1.0),), bottoms=(("trousers", 1.0),), hair=(("hair-short", 1.0),), hat_prob=0.0)
    synthesize(out, subjects=1, poses_per_subject=1, seed=3, workers=1, config=SynthConfig(voxel=0.01, outfit=plain),
               progress=False)
    (out / "dataset.json").unlink()
    return out


# The real cpu-small networks on one scan for 80 steps (about 45 s): TINY's nets are too small to learn in a smoke run.
# The preset's rates are tuned for 1500 steps on 16 scans; on one scan for 80 steps they overshoot (posed IoU 0.53).
SMOKE = dataclasses.replace(
    CPU_SMALL, name="smoke-test",
    train=dataclasses.replace(CPU_SMALL.train, batch_size=1, lr=1e-3, lr_grid=1e-2, weight_average_decay=0.9, max_steps=80,
                              lr_decay_steps=80, skinning_warmup_steps=100,
                              occupancy_warmup_steps=100, skinning_prior=PriorSampling(count=5000, occupancy_count=5000),
                              log_every=1, eval_points=2000, checkpoint_seconds=1e9),
    sampling=SamplingConfig(near_count=8000, uniform_count=2000, surface_count=500, views=0),
)


@pytest.fixture(scope="module")
def smoke_run(one_scan, tmp_path_factory):
    """About a minute: one scan, the cpu-small model, 80 steps."""
    run = tmp_path_factory.mktemp("smoke") / "run"
    metrics = train(one_scan, run, SMOKE, progress=False)
    return run, metrics


def test_smoke_run_trains_and_writes_the_run(smoke_run):
    run, metrics = smoke_run
    log = losses(run)
    assert len(log) == 80
    assert all(np.isfinite(r["total"]) for r in log)
    for name in ("checkpoint.pt", "model.pt", "metrics.json", "loss.png", "log.jsonl"):
        assert (run / name).exists(), name
    assert metrics["steps"] == 80 and 0.0 <= metrics["posed_iou_train"] <= 1.0
    assert metrics["skinning_l1_vs_gt"] is not None and metrics["skinning_l1_vs_gt"] < 2.0
    model = torch.load(run / "model.pt", weights_only=True)
    assert model["kind"] == "gdna-model" and model["rig"] == "cmu_mb" and len(model["bone_names"]) == 31
    assert model["latent_gaussian"]["z_shape"]["mean"].shape == (SMOKE.model.z_shape_dim,)
    assert Config.from_dict(model["config"]) == SMOKE


def test_smoke_run_occupancy_loss_falls(smoke_run):
    """After the warm-ups (whose naked-body start is far off a clothed scan), training itself lowers the posed BCE."""
    occ = np.array([r["occupancy"] for r in losses(smoke_run[0])])
    assert occ[-10:].mean() < 0.8 * occ[10:20].mean()
    # measured 0.600 to 0.661 over train seeds 0, 1, 2, before and after the skinning grid's lookup moved the roots in
    # the 7th decimal (issue 21): 80 steps are chaotic, so the bound leaves room under the lowest
    assert smoke_run[1]["posed_iou_train"] > 0.55


@pytest.fixture
def one_thread():
    """Multi-threaded CPU reductions differ run to run by ~1e-6, so even two uninterrupted runs are
    bit-exact only on one thread (the suite's order used to set this by accident, via gdna fit)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.mark.parametrize("decay", [0.0, 0.8])
def test_resume_is_bit_exact(data, tmp_path, one_thread, decay):
    """Also with a weight average: it is resumed too, and the model file holds it, not the raw weights."""
    cfg = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, max_steps=12, weight_average_decay=decay))
    full = tmp_path / "full"
    train(data, full, cfg, progress=False)
    part = tmp_path / "part"
    train(data, part, cfg, max_steps=5, progress=False)
    train(data, part, cfg, max_steps=12, resume=True, progress=False)
    a, b = losses(full), losses(part)
    assert [r["total"] for r in a] == [r["total"] for r in b]
    sa, sb = load_checkpoint(full / "checkpoint.pt"), load_checkpoint(part / "checkpoint.pt")
    assert all(torch.equal(sa["model"][k], sb["model"][k]) for k in sa["model"])
    written = torch.load(full / "model.pt", weights_only=True)["state_dict"]
    if decay:
        assert all(torch.equal(sa["average"][k], sb["average"][k]) for k in sa["average"])
        assert all(torch.equal(written[k], sa["average"][k]) for k in sa["average"])
        assert not torch.equal(sa["average"]["z_shape.weight"], sa["model"]["z_shape.weight"])
    else:
        assert "average" not in sa
        assert all(torch.equal(written[k], sa["model"][k]) for k in written)


def test_weight_average_follows_the_weights_at_its_decay():
    from gdna_cli.train.averaging import WeightAverage

    net = torch.nn.Linear(2, 1)
    with torch.no_grad():
        net.weight.fill_(1.0)
    average = WeightAverage(net, decay=0.75)
    with torch.no_grad():
        net.weight.fill_(5.0)
    average.update(net)
    average.update(net)
    assert torch.allclose(average.state_dict()["weight"], torch.full((1, 2), 5.0 - 4.0 * 0.75**2))
    average.copy_to(net)
    assert torch.allclose(net.weight, torch.full((1, 2), 2.75))
    with pytest.raises(ValueError):
        WeightAverage(net, decay=1.0)


def test_bad_resume_and_config(data, tmp_path):
    with pytest.raises(GdnaError, match="no checkpoint"):
        train(data, tmp_path / "none", TINY, resume=True, progress=False)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(GdnaError, match="not a readable gdna checkpoint"):
        train(data, bad, TINY, resume=True, progress=False)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    torch.save({"hello": torch.zeros(1)}, foreign / "checkpoint.pt")
    with pytest.raises(GdnaError, match="not a gdna-cli checkpoint"):
        train(data, foreign, TINY, resume=True, progress=False)
    with pytest.raises(GdnaError, match="holds a run already"):
        train(data, foreign, TINY, progress=False)


def test_warm_ups_fit_the_body_weights_and_occupancy(body):
    from gdna_cli.model.fields import GDNAModel
    from gdna_cli.model.targets import PriorSampling, body_targets
    from gdna_cli.train.coarse import warm_up_occupancy, warm_up_skinning

    betas = torch.tensor([[0.5] * 6, [0.2, 0.6, 0.3, 0.8, 0.9, 0.4]])
    targets = body_targets(body, betas, 2, PriorSampling(count=3000, occupancy_count=3000), seed=0)
    assert targets.prior_points.shape == (2, 3000, 3) and targets.prior_weights.shape == (2, 3000, 31)
    torch.testing.assert_close(targets.prior_weights.sum(-1), torch.ones(2, 3000))
    assert 0.2 < float(targets.occupancy_labels.mean()) < 0.8
    model = GDNAModel(TINY.model, 31, 6, 2, body.bone_names)

    def run(fn, **steps):
        cfg = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, **steps))
        return fn(model, targets, betas, cfg, torch.Generator().manual_seed(0))

    first = run(warm_up_skinning, skinning_warmup_steps=1)
    last = run(warm_up_skinning, skinning_warmup_steps=150)
    assert last < 0.5 * first
    first = run(warm_up_occupancy, occupancy_warmup_steps=1)
    last = run(warm_up_occupancy, occupancy_warmup_steps=100)
    assert last < 0.6 * first
    empty = body_targets(body, betas, 2)  # no prior sampled: the warm-ups do nothing
    assert np.isnan(warm_up_skinning(model, empty, betas, TINY, torch.Generator()))


def test_two_process_ddp_run_ends_with_identical_weights(data, tmp_path):
    """torchrun with 2 CPU processes (gloo): only rank 0 writes, both ranks end with the same weights."""
    cfg_path = tmp_path / "ddp.toml"
    cfg_path.write_text(
        'preset = "cpu-small"\n[train]\nbatch_size = 2\nmax_steps = 3\nskinning_warmup_steps = 2\noccupancy_warmup_steps = 2\n'
        "eval_points = 500\nlog_every = 1\n[train.skinning_prior]\ncount = 500\noccupancy_count = 500\n"
        "[model]\ngenerator_channels = [16, 8]\noccupancy_width = 32\nskinning_width = 32\nskinning_grid = [16, 4, 16]\n"
        "[sampling]\nnear_count = 4000\nuniform_count = 2000\nsurface_count = 500\nviews = 0\nnear_per_step = 300\n"
        "uniform_per_step = 50\n"
    )
    worker = ("from gdna_cli.config import load_config\nfrom gdna_cli.train.loop import train\n"
              "if __name__ == '__main__':  # the cache workers are spawned and import this script again\n"
              "    out = train(Path(sys.argv[1]), Path(sys.argv[2]), load_config(sys.argv[3]), progress=False)\n")
    run = tmp_path / "run"
    run_two_ranks(tmp_path, worker, [data, run, cfg_path], port=29531, timeout=600)
    assert len(losses(run)) == 3  # one log, written by rank 0 only
    assert (run / "model.pt").exists() and (run / "checkpoint.pt").exists()


def test_a_stop_signal_ends_the_step_checkpoints_and_resumes_bit_exactly(data, tmp_path, one_thread, monkeypatch):
    """SIGTERM (as Ctrl-C) mid-run: the step in flight finishes, the checkpoint is that step's, no model file is
    written, and --resume gives the same losses and weights as an uninterrupted run."""
    import signal

    import gdna_cli.train.loop as loop
    from gdna_cli.errors import TrainingStopped

    cfg = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, max_steps=10))
    full = tmp_path / "full"
    train(data, full, cfg, progress=False)
    write_log_line = loop._write_log_line

    def signal_at_step_4(log, step, *args):
        write_log_line(log, step, *args)
        if step == 4:
            signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(loop, "_write_log_line", signal_at_step_4)
    part = tmp_path / "part"
    with pytest.raises(TrainingStopped, match="stopped at step 4 of 10"):
        train(data, part, cfg, progress=False)
    assert load_checkpoint(part / "checkpoint.pt")["step"] == 4
    assert not (part / "model.pt").exists() and not (part / "metrics.json").exists()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handlers before the run are back
    monkeypatch.setattr(loop, "_write_log_line", write_log_line)
    train(data, part, cfg, resume=True, progress=False)
    assert [r["total"] for r in losses(full)] == [r["total"] for r in losses(part)]
    sa, sb = load_checkpoint(full / "checkpoint.pt"), load_checkpoint(part / "checkpoint.pt")
    assert all(torch.equal(sa["model"][k], sb["model"][k]) for k in sa["model"])


def test_gdna_train_stops_on_sigterm_with_exit_130_and_a_resume_hint(data, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg_path = tmp_path / "stop.toml"
    cfg_path.write_text(_SUBPROCESS_CONFIG.replace("checkpoint_seconds = 0.0", "checkpoint_seconds = 1e9"))
    run = tmp_path / "run"
    cmd = [sys.executable, "-c", "from gdna_cli.cli import main; main()", "train", str(data), "--out", str(run),
           "--config", str(cfg_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None and not (
                (run / "log.jsonl").exists() and len(losses(run)) >= 3):
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read()[-2000:]
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-2000:]
    step = load_checkpoint(run / "checkpoint.pt")["step"]  # only the stop wrote it (interval 1e9 s)
    assert step == max(r["step"] for r in losses(run)) and step >= 3
    assert f"stopped at step {step} of 10000" in err and "--resume" in err and "Traceback" not in err


_SUBPROCESS_CONFIG = (
    'preset = "cpu-small"\n[train]\nbatch_size = 2\nmax_steps = 10000\nskinning_warmup_steps = 2\n'
    "occupancy_warmup_steps = 2\neval_points = 500\nlog_every = 1\ncheckpoint_seconds = 0.0\n"
    "[train.skinning_prior]\ncount = 500\noccupancy_count = 500\n"
    "[model]\ngenerator_channels = [16, 8]\noccupancy_width = 32\nskinning_width = 32\nskinning_grid = [16, 4, 16]\n"
    "[sampling]\nnear_count = 4000\nuniform_count = 2000\nsurface_count = 500\nviews = 0\nnear_per_step = 300\n"
    "uniform_per_step = 50\n"
)


def test_kill_9_loses_at_most_one_checkpoint_interval(data, tmp_path):
    """SIGKILL a running `gdna train`: the checkpoint is whole, within one interval of the last step, and --resume finishes."""
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg_path = tmp_path / "kill.toml"
    cfg_path.write_text(_SUBPROCESS_CONFIG)
    run = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", "from gdna_cli.cli import main; main()", "train", str(data), "--out", str(run),
           "--config", str(cfg_path), "--stage", "coarse"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            if (run / "log.jsonl").exists() and len(losses(run)) >= 6:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        os.kill(proc.pid, signal.SIGKILL)  # mid-step, possibly mid-checkpoint
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    logged = max(r["step"] for r in losses(run))
    state = load_checkpoint(run / "checkpoint.pt")  # whole: written atomically
    assert logged - 1 <= state["step"] <= logged  # checkpoint_seconds = 0: at most one step (the interval) is lost
    done = subprocess.run(cmd + ["--resume", "--max-steps", str(state["step"] + 3)], capture_output=True, text=True,
                          timeout=600, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    steps = [r["step"] for r in losses(run)]
    assert steps == list(range(1, state["step"] + 4))  # the killed run's extra lines are dropped, then redone once
    assert (run / "model.pt").exists() and not list(run.glob(".*.tmp"))


def test_config_files(tmp_path):
    assert load_config(None).name == "cpu-small" and load_config("paper").model.occupancy_width == 256
    good = tmp_path / "c.toml"
    good.write_text('preset = "cpu-small"\n[train]\nlr = 0.002\nbatch_size = 4\n[model]\nskinning_grid = [32, 8, 32]\n')
    cfg = load_config(good)
    assert cfg.train.lr == 0.002 and cfg.train.batch_size == 4 and cfg.model.skinning_grid == (32, 8, 32)
    for text, msg in [("[train]\nno_such_key = 1\n", "unknown key 'no_such_key'"),
                      ("[train]\nlr = 'fast'\n", "must be float"),
                      ("[train]\nbatch_size = 2.5\n", "must be int"),
                      ("[model]\nskinning_grid = [1, 2]\n", "must have 3 values"),
                      ("[other]\nx = 1\n", "unknown section"),
                      ("preset = 'huge'\n", "unknown preset"),
                      ("not toml [", "not a readable TOML")]:
        path = tmp_path / "bad.toml"
        path.write_text(text)
        with pytest.raises(ConfigError, match=msg):
            load_config(path)
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "missing.toml")


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(data, tmp_path, monkeypatch):
    from gdna_cli.train import coarse as train_module

    real = train_module.step_losses
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        out = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 4:
            out["total"] = out["total"] * float("nan")
        return out

    monkeypatch.setattr(train_module, "step_losses", poisoned)
    cfg = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, max_steps=8, checkpoint_seconds=0.0))
    run = tmp_path / "nan"
    with pytest.raises(GdnaError, match="non-finite"):
        train(data, run, cfg, progress=False)
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["step"] == 3
    assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())
    assert not (run / "model.pt").exists()


def test_latent_codes_and_style_layers_learn_from_the_zero_start():
    """Zero-initialised codes must still get gradients (a zero style weight would be a saddle point)."""
    from gdna_cli.model.fields import GDNAModel
    from gdna_cli.train.coarse import learning_rate, make_optimizer

    torch.manual_seed(0)
    cfg = CPU_SMALL
    names = _bone_names()
    core = GDNAModel(cfg.model, len(names), 6, 4, names)
    z = core.z_shape(torch.arange(4))
    assert bool((z == 0).all())
    volume = core.features(z)
    assert torch.allclose(volume[0], volume[3])  # equal codes, equal volumes at the start
    target = torch.randn_like(volume)
    opt = make_optimizer(core, cfg)
    ((volume - target) ** 2).mean().backward()
    assert float(core.z_shape.weight.grad.abs().sum()) > 0  # the codes move first ...
    opt.step()
    opt.zero_grad()
    ((core.features(core.z_shape(torch.arange(4))) - target) ** 2).mean().backward()
    assert float(core.generator.norm0.style.weight.grad.abs().sum()) > 0  # ... then the style layers
    rates = sorted(g["lr"] for g in opt.param_groups)
    assert rates == sorted([cfg.train.lr, cfg.train.lr_latent, cfg.train.lr_grid])
    assert (learning_rate(cfg.train.lr_decay_steps, cfg, cfg.train.lr_latent)
            == pytest.approx(cfg.train.lr_latent * cfg.train.lr_min_ratio))


def test_shared_grid_is_one_learned_field_for_all_subjects():
    """The shared feature grid starts at zero, learns from a zero start, and a batch of subjects
    sees the same grid values as each subject alone."""
    from gdna_cli.model.fields import GDNAModel
    from gdna_cli.train.coarse import make_optimizer

    torch.manual_seed(0)
    cfg = CPU_SMALL
    assert cfg.model.shared_grid_channels > 0
    names = _bone_names()
    core = GDNAModel(cfg.model, len(names), 6, 3, names)
    assert core.shared_grid.shape == (1, cfg.model.shared_grid_channels, *cfg.model.shared_grid_shape)
    assert bool((core.shared_grid == 0).all())
    with torch.no_grad():
        core.shared_grid.normal_()
    x = torch.rand(3, 50, 3) - 0.5
    betas = torch.rand(3, 6)
    volume = core.features(torch.randn(3, cfg.model.z_shape_dim))
    batched, _ = core.occupancy_logits(x, betas, volume)
    alone = torch.cat([core.occupancy_logits(x[i : i + 1], betas[i : i + 1], volume[i : i + 1])[0] for i in range(3)])
    assert torch.allclose(batched, alone, atol=1e-5)
    with torch.no_grad():
        core.shared_grid.zero_()
    opt = make_optimizer(core, cfg)
    logits, _ = core.occupancy_logits(x, betas, volume.detach())
    logits.sum().backward()
    assert float(core.shared_grid.grad.abs().sum()) > 0
    grid_group = [g for g in opt.param_groups if any(p is core.shared_grid for p in g["params"])]
    assert len(grid_group) == 1 and grid_group[0]["lr"] == cfg.train.lr_grid


def _bone_names():
    from gdna_cli.body import load_body_model

    return load_body_model().bone_names


def test_warm_up_steps_draw_a_bounded_set_of_scans():
    from gdna_cli.train.coarse import warmup_subjects

    g = torch.Generator().manual_seed(0)
    state = g.get_state()
    assert torch.equal(warmup_subjects(8, 16, g, torch.device("cpu")), torch.arange(8))
    assert torch.equal(g.get_state(), state)  # small runs draw nothing: their warm-ups are unchanged
    picks = [warmup_subjects(256, 16, g, torch.device("cpu")) for _ in range(50)]
    assert all(len(p) == 16 and len(set(p.tolist())) == 16 and int(p.max()) < 256 for p in picks)
    assert len(set(torch.cat(picks).tolist())) > 200  # the draws cover the scans


def test_loss_plot_gives_each_curve_its_own_colour_whichever_curves_are_logged(tmp_path):
    import json

    from PIL import Image

    from gdna_cli.train.plots import COLOURS, CURVES, write_loss_plot

    log = tmp_path / "log.jsonl"
    log.write_text("\n".join(json.dumps({"step": s, "total": 1.0 / s, "warp": 1e-3 / s}) for s in range(1, 20)))
    pixels = {tuple(p) for p in np.asarray(Image.open(write_loss_plot(log, tmp_path / "loss.png")).convert("RGB")).reshape(-1, 3)}
    assert COLOURS[CURVES.index("warp")] in pixels  # warp keeps its colour without body_skinning before it
    assert COLOURS[CURVES.index("body_skinning")] not in pixels
