# ruff: noqa: B007  (a one-off measurement script, kept as it was run)
import sys
import time
from pathlib import Path

import torch

from gdna_cli.body import load_body_model
from gdna_cli.config import Config
from gdna_cli.model import deformer
from gdna_cli.model.fields import GDNAModel
from gdna_cli.threads import run_chunks
from gdna_cli.train.checkpoints import load_checkpoint

torch.set_num_threads(2)
torch.set_flush_denormal(True)
body = load_body_model()
state = load_checkpoint(Path(sys.argv[1]))
cfg = Config.from_dict(state["config"])
core = GDNAModel(cfg.model, body.num_bones, 6, len(state["ids"]), body.bone_names)
core.load_state_dict(state["model"])
g = torch.Generator().manual_seed(0)
idx = torch.randperm(len(state["ids"]), generator=g)[:8]
z = core.z_shape(idx).detach()
betas = torch.randn(8, 6, generator=g) * 0.5
transforms = torch.eye(4).expand(8, body.num_bones, 4, 4).clone()
fn = core.weights_fn(betas, z)
serial = deformer.chunked_rows


def threaded(fn, x, subject, chunk=deformer.FIELD_CHUNK):
    if len(x) <= chunk:
        return fn(x, subject)
    out = [None] * (-(-len(x) // chunk))

    def part(s, e):
        out[s // chunk] = fn(x[s:e], subject[s:e])

    run_chunks(part, len(x), chunk, 2)
    return torch.cat(out)


res = {}
for rep in range(4):
    for name, f in (("omp", serial), ("threads", threaded)):
        deformer.chunked_rows = f
        with torch.no_grad():
            s = time.perf_counter()
            grid = deformer.build_skinning_grid(fn, transforms, core.box_min, core.box_max, cfg.model.skinning_grid)
            el = time.perf_counter() - s
        res.setdefault(name, []).append(el)
        res[name + "_rows"] = grid.rows
for name in ("omp", "threads"):
    print(name, ["%.0f" % (v * 1000) for v in res[name]])
print("max diff", (res["omp_rows"] - res["threads_rows"]).abs().max().item())
