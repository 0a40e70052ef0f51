"""A 3x3x3 Conv3d (stride 1, padding 1) whose weight gradient is a few large matrix products on the CPU.

oneDNN's CPU backward for the weight of a 3D convolution with few channels (the generator's
32 -> 16 at 32x16x32 voxels) runs at a fraction of its forward's speed. On channels-last
volumes the weight gradient is instead 27 products of contiguous row blocks: with the input
zero-padded and both tensors flattened to (voxels, channels), the kernel tap (i, j, k) pairs
output voxel p with input voxel p + s(i, j, k), a constant row shift, so

    dL/dW[:, :, i, j, k] = G[0:L].T @ X[s : s + L]

where G holds the output gradient at the same padded positions (zero elsewhere), over all
batch entries at once (a shift never crosses into the next entry's block: those rows of G are
zero). The input gradient is the forward convolution of the output gradient with the kernel
flipped in space and transposed in channels (stride 1, padding 1): oneDNN's backward-data
kernel took 40x the time of that forward for the 32 -> 16 layer (4.3 s against 0.10 s at batch
8, 2 threads, a loaded machine). The bias gradient is a sum. Elsewhere than on the CPU (or for
other kernel shapes) this is plain ``F.conv3d``.

Shapes: x (B, Ci, D, H, W), weight (Co, Ci, 3, 3, 3), bias (Co,) -> (B, Co, D, H, W).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable


def conv3x3(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """F.conv3d(x, weight, bias, padding=1); on the CPU with this module's weight gradient, and one volume's
    convolutions (forward and input gradient) as :func:`shifted_products`."""
    if x.device.type != "cpu" or tuple(weight.shape[2:]) != (3, 3, 3):
        return F.conv3d(x, weight, bias, padding=1)
    if not torch.is_grad_enabled():
        return _forward(x, weight, bias)
    return _Conv3x3.apply(x, weight, bias)


def _forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """The forward convolution on the CPU: :func:`shifted_products` for one volume, where oneDNN is slow (measured,
    2 threads, 32 -> 16 channels at 32x16x32: 52 ms against 5.5 ms; at batch 2, 5.3 ms against 11.7 ms), else
    oneDNN's kernel (batch 8: 27 ms against 61 ms)."""
    if x.shape[0] == 1:
        return shifted_products(x, weight, bias)
    return F.conv3d(x.contiguous(memory_format=torch.channels_last_3d), weight, bias, padding=1)


def shifted_products(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """A 3x3x3 convolution with padding 1 as 27 matrix products of shifted row blocks (the module docstring's
    shifts, here for the forward pass): with the input zero-padded and flattened to (voxels, Ci), output row p sums
    X[p + s(i, j, k)] @ W[:, :, i, j, k].T over the taps. Returns a channels-last (B, Co, D, H, W)."""
    b, _, d, h, w = x.shape
    co = weight.shape[0]
    xf, shifts, length = _padded_rows(x)
    taps = weight.permute(2, 3, 4, 1, 0).to(x.dtype).reshape(27, -1, co)  # (27, Ci, Co), in the shifts' order
    full = x.new_empty(len(xf), co)
    out = full[:length]
    if bias is None:
        out.zero_()
    else:
        out.copy_(bias.to(x.dtype).expand(length, co))
    for tap, shift in enumerate(shifts):
        out.addmm_(xf[shift : shift + length], taps[tap])
    # row p of padded voxel (n, z, y, x) holds output voxel (n, z, y, x): the block's first D x H x W of them
    return full.view(b, d + 2, h + 2, w + 2, co)[:, :d, :h, :w].permute(0, 4, 1, 2, 3)


# Rows of G per block of the weight gradient: the 27 taps' products run block by block, so that a block of G and the
# window of X its taps read (16384 x (16 + 32) floats, 3 MB, for the generator's last layer) stay in the CPU's caches
# across the 27 products instead of being read from memory 27 times. Measured on the 2-core Zen 3 guest, 2 threads,
# batch 8: 32 -> 16 channels at 32x16x32 voxels 95.6 -> 56.2 ms, 64 -> 32 at 16x8x16 24.0 -> 25.7 ms
# (2026-12-18, docs/runs/speed-2026-12-18b/wgrad.py; 4096 rows: 63.1 and 24.9 ms).
WEIGHT_GRADIENT_BLOCK = 16384


def weight_gradient(x: torch.Tensor, grad: torch.Tensor, block: int = WEIGHT_GRADIENT_BLOCK) -> torch.Tensor:
    """dL/dW of a 3x3x3 convolution with padding 1. x: (B, Ci, D, H, W); grad: (B, Co, D, H, W) -> (Co, Ci, 3, 3, 3).

    The module docstring's 27 products, summed over blocks of ``block`` rows of G."""
    b, ci, d, h, w = x.shape
    co = grad.shape[1]
    xf, shifts, length = _padded_rows(x)
    gp = grad.new_zeros(b, d + 2, h + 2, w + 2, co)
    gp[:, :d, :h, :w] = grad.permute(0, 2, 3, 4, 1)
    gf = gp.reshape(-1, co)  # the first ``length`` rows can pair with every tap
    out = x.new_zeros(27, co, ci)
    for start in range(0, length, block):
        n = min(block, length - start)
        gt = gf[start : start + n].T
        for tap, shift in enumerate(shifts):
            out[tap].addmm_(gt, xf[start + shift : start + shift + n])
    return out.view(3, 3, 3, co, ci).permute(3, 4, 0, 1, 2).contiguous()


def _padded_rows(x: torch.Tensor) -> tuple[torch.Tensor, list[int], int]:
    """The module docstring's geometry. x: (B, C, D, H, W) -> its zero-padded channels-last rows
    (B * (D+2) * (H+2) * (W+2), C), the row shift s(i, j, k) of each of the 27 taps in (i, j, k) raster order, and
    the number of rows that every shift can reach."""
    b, c, d, h, w = x.shape
    xp = x.new_zeros(b, d + 2, h + 2, w + 2, c)
    xp[:, 1:-1, 1:-1, 1:-1] = x.permute(0, 2, 3, 4, 1)
    rows = xp.reshape(-1, c)
    plane, row = (h + 2) * (w + 2), w + 2
    shifts = [i * plane + j * row + k for i in range(3) for j in range(3) for k in range(3)]
    return rows, shifts, len(rows) - shifts[-1]


class _Conv3x3(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return _forward(x, weight, bias)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        need_x, need_w, need_b = ctx.needs_input_grad
        grad_x = grad_b = grad_w = None
        if need_x:  # the forward convolution of the gradient with the flipped, transposed kernel
            grad_x = _forward(grad, weight.flip(2, 3, 4).transpose(0, 1).contiguous(), None)
        if need_b and ctx.has_bias:
            grad_b = grad.sum((0, 2, 3, 4))
        if need_w:
            grad_w = weight_gradient(x, grad)
        return grad_x, grad_w, grad_b
