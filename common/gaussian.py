"""The diagonal-Gaussian formulas every part shares, for numpy arrays and torch tensors alike
(actors run numpy, the learner torch): one definition each, so the two sides cannot drift."""

from __future__ import annotations

import numpy as np


def _exp(x):
    return np.exp(x) if isinstance(x, (np.ndarray, np.generic, float)) else x.exp()


LOGVAR_RANGE = (-20.0, 5.0)
"""Every encoder's log-variance is clamped into this range (sigma from 4.5e-5 to 12): the torch
networks, the numpy inference the actors run, and the pose VAE."""


def clamp_logvar(logvar):
    lo, hi = LOGVAR_RANGE
    return np.clip(logvar, lo, hi) if isinstance(logvar, (np.ndarray, np.generic, float)) else logvar.clamp(lo, hi)


def reparameterize(mu, logvar, eps):
    """z = mu + sigma * eps with sigma = exp(logvar / 2): a sample of N(mu, diag(exp(logvar)))
    from standard-normal noise ``eps``, differentiable in mu and logvar."""
    return mu + _exp(0.5 * logvar) * eps


def pool_posteriors(mu, logvar):
    """The posterior of a set of windows from theirs, ``mu`` and ``logvar`` (n, k, d): the mean
    of their means and the mean of their log-variances (n, d) (``episode_code =
    "demonstration"``). The mean of the means drops what varies along one demonstration (where a
    window lies on it) and keeps what its windows share; the noise keeps one window's scale."""
    return mu.mean(1), logvar.mean(1)


def gaussian_kl_standard(mu, logvar):
    """KL(N(mu, diag(exp(logvar))) || N(0, I)) per row, summed over the last dimension."""
    return 0.5 * (mu ** 2 + _exp(logvar) - 1.0 - logvar).sum(-1)


# the kernel scales of :func:`mmd2`, as multiples of 2 * dim (the expected squared distance of
# two independent N(0, I) samples): a sum over scales keeps a gradient when the two sets are
# far apart (the broad scales) and resolves their shape when they are close (the narrow ones)
MMD_SCALES = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)


def _sq_dist(a, b):
    d2 = (a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :] - 2.0 * (a @ b.T)
    return d2 * (d2 > 0)    # rounding can make a zero distance slightly negative


def mmd2(x, y, scales=MMD_SCALES):
    """The unbiased estimate of the squared maximum mean discrepancy between the distributions
    that rows of ``x`` (n, d) and ``y`` (m, d) are samples of (n, m >= 2), with the inverse
    multiquadric kernel k(a, b) = sum_s C_s / (C_s + |a - b|^2), C_s = 2 * d * s over ``scales``.
    0 in expectation when both come from one distribution; differentiable in both (torch)."""
    n, m, d = x.shape[0], y.shape[0], x.shape[-1]
    if n < 2 or m < 2:
        raise ValueError(f"mmd2 needs at least 2 samples on each side, got {n} and {m}")

    def k(a, b):
        d2 = _sq_dist(a, b)
        return sum(c / (c + d2) for c in (2.0 * d * s for s in scales))

    same = len(scales)   # k(a, a): each scale gives 1
    kxx = (k(x, x).sum() - n * same) / (n * (n - 1))
    kyy = (k(y, y).sum() - m * same) / (m * (m - 1))
    return kxx + kyy - 2.0 * k(x, y).mean()
