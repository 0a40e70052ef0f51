# ruff: noqa: B023,E402,UP031  (a one-off measurement script, kept as it was run)
import time

import torch

from gdna_cli.model.nets import conv

torch.set_num_threads(2)


def blocked(x, grad, block):
    b, ci, d, h, w = x.shape
    co = grad.shape[1]
    xf, shifts, length = conv._padded_rows(x)
    gp = grad.new_zeros(b, d + 2, h + 2, w + 2, co)
    gp[:, :d, :h, :w] = grad.permute(0, 2, 3, 4, 1)
    gf = gp.reshape(-1, co)
    out = x.new_zeros(27, co, ci)
    for start in range(0, length, block):
        n = min(block, length - start)
        gt = gf[start : start + n].T
        for tap, shift in enumerate(shifts):
            out[tap].addmm_(gt, xf[start + shift : start + shift + n])
    return out.view(3, 3, 3, co, ci).permute(3, 4, 0, 1, 2).contiguous()


def t(f, n=10):
    f()
    s = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - s) / n * 1e3


for shape_x, co in [((8, 32, 32, 16, 32), 16), ((8, 64, 16, 8, 16), 32)]:
    x = torch.randn(*shape_x).contiguous(memory_format=torch.channels_last_3d)
    g = torch.randn(shape_x[0], co, *shape_x[2:]).contiguous(memory_format=torch.channels_last_3d)
    ref = conv.weight_gradient(x, g)
    print(shape_x, co, "current %.1f ms" % t(lambda: conv.weight_gradient(x, g)))
    for block in (2048, 4096, 8192, 16384):
        out = blocked(x, g, block)
        print("   block", block, "%.1f ms" % t(lambda: blocked(x, g, block)), "maxdiff %.2e" % (out - ref).abs().max().item())
from gdna_cli.threads import run_ranges


def threaded(x, grad, block=16384):
    b, ci, d, h, w = x.shape
    co = grad.shape[1]
    xf, shifts, length = conv._padded_rows(x)
    gp = grad.new_zeros(b, d + 2, h + 2, w + 2, co)
    gp[:, :d, :h, :w] = grad.permute(0, 2, 3, 4, 1)
    gf = gp.reshape(-1, co)
    nblocks = -(-length // block)
    parts = x.new_zeros(nblocks, 27, co, ci)

    def run(b0, b1):
        for k in range(b0, b1):
            start = k * block
            n = min(block, length - start)
            gt = gf[start : start + n].T
            for tap, shift in enumerate(shifts):
                parts[k, tap].addmm_(gt, xf[start + shift : start + shift + n])

    run_ranges(run, nblocks, 2)
    out = parts.sum(0)
    return out.view(3, 3, 3, co, ci).permute(3, 4, 0, 1, 2).contiguous()


for shape_x, co in [((8, 32, 32, 16, 32), 16), ((8, 64, 16, 8, 16), 32)]:
    x = torch.randn(*shape_x).contiguous(memory_format=torch.channels_last_3d)
    g = torch.randn(shape_x[0], co, *shape_x[2:]).contiguous(memory_format=torch.channels_last_3d)
    ref = conv.weight_gradient(x, g)
    print(shape_x, "blocked %.1f" % t(lambda: conv.weight_gradient(x, g)))
    for blk in (4096, 8192, 16384):
        print(
            "  threaded", blk, "%.1f ms" % t(lambda: threaded(x, g, blk)), "%.1e" % (threaded(x, g, blk) - ref).abs().max().item()
        )
