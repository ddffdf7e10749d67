"""The diagonal-Gaussian formulas every part shares, for numpy arrays and torch tensors alike
(actors run numpy, the learner torch): one definition each, so the two sides cannot drift."""

from __future__ import annotations

import numpy as np


def _exp(x):
    return np.exp(x) if isinstance(x, (np.ndarray, np.generic, float)) else x.exp()


def reparameterize(mu, logvar, eps):
    """z = mu + sigma * eps with sigma = exp(logvar / 2): a sample of N(mu, diag(exp(logvar)))
    from standard-normal noise ``eps``, differentiable in mu and logvar."""
    return mu + _exp(0.5 * logvar) * eps


def gaussian_kl_standard(mu, logvar):
    """KL(N(mu, diag(exp(logvar))) || N(0, I)) per row, summed over the last dimension."""
    return 0.5 * (mu ** 2 + _exp(logvar) - 1.0 - logvar).sum(-1)
