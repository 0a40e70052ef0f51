# ruff: noqa: E741  (a one-off measurement script, kept as it was run)
"""torch.profiler op table of full stage-one steps from a checkpoint (the benchmark's step)."""

import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from gdna_cli.body import load_body_model
from gdna_cli.config import CPU_SMALL
from gdna_cli.data.dataset import ScanDataset, make_loader, set_loader_epoch
from gdna_cli.model.fields import GDNAModel
from gdna_cli.model.targets import body_targets
from gdna_cli.train import coarse
from gdna_cli.train.checkpoints import load_checkpoint

torch.set_num_threads(2)
torch.set_flush_denormal(True)
body = load_body_model()
config = CPU_SMALL
t = config.train
ds = ScanDataset(Path(sys.argv[1]), split="train", config=config.sampling, seed=t.seed, body=body, progress=False)
loader = make_loader(ds, batch_size=8, shuffle=True, seed=t.seed, drop_last=True)
set_loader_epoch(loader, 0)
batches = [b for _, b in zip(range(5), loader)]
targets = body_targets(body, ds.betas, t.bone_samples_per_bone, t.skinning_prior, t.seed)
state = load_checkpoint(Path(sys.argv[2]))
core = GDNAModel(config.model, body.num_bones, 6, ds.num_scans, body.bone_names)
core.load_state_dict(state["model"])
loss = coarse.StageOneLoss(core, targets, config, torch.Generator().manual_seed(1))
opt = coarse.make_optimizer(core, config)
opt.load_state_dict(state["optimizer"])


def step(i, b):
    coarse.set_learning_rates(opt, state["step"] + i, config)
    l = loss(b, state["step"] + i)
    opt.zero_grad(set_to_none=True)
    l["total"].backward()
    torch.nn.utils.clip_grad_norm_(core.parameters(), t.grad_clip)
    opt.step()


step(0, batches[0])
s = time.perf_counter()
step(1, batches[1])
print("step", time.perf_counter() - s)
with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
    for i in (2, 3, 4):
        step(i, batches[i])
print(prof.key_averages(group_by_input_shape=True).table(sort_by="self_cpu_time_total", row_limit=30))
