# ruff: noqa: B023  (a one-off measurement script, kept as it was run)
import time

import torch

from gdna_cli.model.grids import sample_rows, sample_stacked, stack_subjects, voxel_rows

torch.set_num_threads(2)
g = torch.Generator().manual_seed(0)
lo, hi = torch.tensor([-0.95, -0.5, -1.05]), torch.tensor([0.95, 0.4, 1.15])


def t(f, n=10):
    f()
    s = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - s) / n * 1e3


for (b, c, d, h, w), m in [((8, 16, 32, 16, 32), 18000), ((8, 16, 32, 16, 32), 60000)]:
    vol0 = torch.randn(b, c, d, h, w, generator=g).contiguous(memory_format=torch.channels_last_3d)
    x0 = lo + (hi - lo) * torch.rand(m, 3, generator=g)
    subject = torch.randint(b, (m,), generator=g)
    gout = torch.randn(m, c, generator=g)

    def run(kind, grad=True):
        vol = vol0.clone().requires_grad_(grad)
        x = x0.clone().requires_grad_(grad)
        if kind == "grid_sample":
            out = sample_stacked(stack_subjects(vol), d, x, subject, lo, hi)
        else:
            out = sample_rows(voxel_rows(vol), (d, h, w), x, subject, lo, hi)
        if grad:
            out.backward(gout)
            return out, vol.grad, x.grad
        return (out,)

    a, b_ = run("grid_sample"), run("rows")
    print([f"{(p - q).abs().max().item():.1e}" for p, q in zip(a, b_)])
    for kind in ("grid_sample", "rows"):
        print(f"{m} {kind:12s} fwd {t(lambda: run(kind, False)):.2f} ms  fwd+bwd {t(lambda: run(kind)):.2f} ms")
# which is right: central differences of the summed weighted output wrt x
vol = vol0.double()
x = x0[:50].double().requires_grad_(True)
s = subject[:50]
go = gout[:50].double()
for kind in ("grid_sample", "rows"):
    f = (
        (lambda xx: (sample_stacked(stack_subjects(vol), d, xx, s, lo.double(), hi.double()) * go).sum())
        if kind == "grid_sample"
        else (lambda xx: (sample_rows(voxel_rows(vol), (d, h, w), xx, s, lo.double(), hi.double()) * go).sum())
    )
    xx = x.detach().clone().requires_grad_(True)
    f(xx).backward()
    eps = 1e-6
    fd = torch.zeros_like(xx)
    for i in range(3):
        e = torch.zeros(3, dtype=torch.double)
        e[i] = eps
        for r in range(50):
            xp = x.detach().clone()
            xp[r] += e
            xm = x.detach().clone()
            xm[r] -= e
            fd[r, i] = 0  # placeholder
    # per-row fd via vectorised perturbation (rows independent)
    for i in range(3):
        e = torch.zeros(3, dtype=torch.double)
        e[i] = eps
        fp = (sample_rows(voxel_rows(vol), (d, h, w), x.detach() + e, s, lo.double(), hi.double()) * go).sum(-1)
        fm = (sample_rows(voxel_rows(vol), (d, h, w), x.detach() - e, s, lo.double(), hi.double()) * go).sum(-1)
        fd[:, i] = (fp - fm) / (2 * eps)
    print(kind, "max |grad - fd|", (xx.grad - fd).abs().max().item(), "max |fd|", fd.abs().max().item())
