"""The latent prior that ``gdna sample`` draws codes from: a Gaussian in the span of the training codes.

The training codes of an auto-decoder are few (S, one per scan) in many dimensions (Z = 64). A
per-dimension Gaussian fitted to them (``latent_gaussian`` in the model file) puts almost all of
a draw's energy in directions no training code has (S - 1 of Z dimensions are spanned), and the
networks decode such codes to about the mean person (issue 17). This prior is the sample
mean and the full sample covariance of the codes instead, which has rank at most S - 1, kept as
its eigen-decomposition: a draw is

    z = mean + sum_k scale_k * eps_k * basis_k,   eps_k ~ N(0, 1), k < K <= S - 1,

so every draw lies in the affine span of the training codes, with their spread along each
principal direction. ``scale_k`` are standard deviations (unbiased covariance, as the diagonal
Gaussian's ``std``), so a truncation ``|eps_k| <= T`` keeps its meaning: T standard deviations.

The second prior, ``code_mixture_from_codes``, draws near the training codes themselves: a Gaussian kernel
around each training code (a smoothed bootstrap), shrunk towards the mean so that the covariance stays the
codes' own. In the PCA Gaussian's whitened coordinates w (w_j of training code j, unit variance along every
direction), a draw is

    u = a * w_j + h * eps,   j uniform over the codes,   eps_k ~ N(0, 1),   a = sqrt(1 - h^2),

and z = mean + (scale * u) @ basis: the mean and covariance of the PCA Gaussian, but mass only where the codes
are. h (the bandwidth) -> 1 is the PCA Gaussian again, h -> 0 a training code. A truncation T keeps its meaning,
|u_k| <= T standard deviations along each principal direction: eps_k is drawn from the normal truncated to the
interval that puts u_k there.

Pure torch, no I/O: the model file stores the dict as plain tensors (formats.modelfile).
"""

from __future__ import annotations

import torch

PRIOR_KIND = "pca-gaussian"
MIXTURE_KIND = "code-mixture"
# The code mixture's default bandwidth h (in standard deviations of each principal direction): chosen before any
# measurement as halfway between the codes themselves (0) and the PCA Gaussian (1); docs/runs/v6 measures it.
MIXTURE_BANDWIDTH = 0.5
# Principal directions whose standard deviation is below this fraction of the largest one are
# dropped: they are round-off of the rank S - 1 covariance (e.g. 1.5e-7 against 2.4 on v4's codes).
RELATIVE_TOLERANCE = 1e-5


def latent_prior_from_codes(codes: torch.Tensor, rel_tol: float = RELATIVE_TOLERANCE) -> dict:
    """Full-covariance Gaussian in the PCA span of codes (S, Z).

    Returns {"kind": "pca-gaussian", "mean": (Z,), "basis": (K, Z) orthonormal rows,
    "scale": (K,) standard deviations, descending}, float32, with K <= S - 1 (K = 0 for one code or
    identical codes: every draw is the mean). Each basis row's largest-magnitude entry is positive, so the
    decomposition (and hence a seeded draw) does not depend on the SVD's sign choice.
    """
    if codes.ndim != 2:
        raise ValueError(f"codes must be (S, Z), got shape {tuple(codes.shape)}")
    c = codes.detach().to("cpu", torch.float64)
    s, z = c.shape
    mean = c.mean(0)
    if s < 2:
        return {"kind": PRIOR_KIND, "mean": mean.float(), "basis": torch.zeros(0, z), "scale": torch.zeros(0)}
    _, sv, vh = torch.linalg.svd(c - mean, full_matrices=False)  # (min(S, Z),), (min(S, Z), Z)
    scale = sv / (s - 1) ** 0.5
    keep = scale > rel_tol * scale[0] if scale[0] > 0 else torch.zeros_like(scale, dtype=torch.bool)
    basis, scale = vh[keep], scale[keep]
    pivot = basis.abs().argmax(1)
    signs = torch.sign(basis.gather(1, pivot[:, None]))
    return {"kind": PRIOR_KIND, "mean": mean.float(), "basis": (basis * signs).float().contiguous(),
            "scale": scale.float().contiguous()}


def check_latent_prior(prior: dict, dim: int) -> None:
    """ValueError unless prior is a pca-gaussian over codes of ``dim`` dimensions with matching shapes."""
    if prior.get("kind") != PRIOR_KIND:
        raise ValueError(f"latent prior kind {prior.get('kind')!r}, expected {PRIOR_KIND!r}")
    mean, basis, scale = prior["mean"], prior["basis"], prior["scale"]
    k = scale.shape[0] if scale.ndim == 1 else -1
    if mean.shape != (dim,) or basis.shape != (k, dim):
        raise ValueError(f"latent prior shapes mean {tuple(mean.shape)}, basis {tuple(basis.shape)}, "
                         f"scale {tuple(scale.shape)} for {dim}-d codes")


def prior_covariance(prior: dict) -> torch.Tensor:
    """The prior's covariance (Z, Z): basis^T diag(scale^2) basis."""
    b = prior["basis"].double()
    return (b.T * prior["scale"].double() ** 2) @ b


def code_mixture(prior: dict, codes: torch.Tensor, bandwidth: float | None = None) -> dict:
    """Shrunk Gaussian-kernel mixture over codes (S, Z) in the span of ``prior``, their PCA Gaussian
    (:func:`latent_prior_from_codes` of the same codes, as a model file stores it).

    Returns the prior's {mean (Z,), basis (K, Z), scale (K,)} with "kind" "code-mixture", "whitened" (S, K): each
    code's coordinates along the basis in units of scale, and "bandwidth" () the kernel's h in (0, 1] (None:
    MIXTURE_BANDWIDTH).
    """
    bandwidth = MIXTURE_BANDWIDTH if bandwidth is None else bandwidth
    if not 0 < float(bandwidth) <= 1:
        raise ValueError(f"mixture bandwidth must be in (0, 1], got {bandwidth}")
    c = codes.detach().to("cpu", torch.float64)
    whitened = ((c - prior["mean"].double()) @ prior["basis"].double().T) / prior["scale"].double()
    return {**prior, "kind": MIXTURE_KIND, "whitened": whitened.float().contiguous(),
            "bandwidth": torch.tensor(float(bandwidth))}


def code_mixture_from_codes(codes: torch.Tensor, bandwidth: float | None = None,
                            rel_tol: float = RELATIVE_TOLERANCE) -> dict:
    """:func:`code_mixture` over codes (S, Z) in the span of their own PCA Gaussian."""
    return code_mixture(latent_prior_from_codes(codes, rel_tol), codes, bandwidth)
