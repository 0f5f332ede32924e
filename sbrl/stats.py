"""Small statistics helpers: Gaussian likelihoods and confidence intervals of safe rates."""

from __future__ import annotations

import math

import torch

LOG_2PI = math.log(2 * math.pi)


def gaussian_nll(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Per-coordinate NLL of ``x`` under ``N(mean, std^2)`` (no reduction).

    Example:
        >>> gaussian_nll(torch.zeros(1), torch.zeros(1), torch.ones(1))
        tensor([0.9189])
    """
    return 0.5 * ((x - mean) / std) ** 2 + std.log() + 0.5 * LOG_2PI


def clustered_mean_stderr(values: torch.Tensor, clusters: torch.Tensor) -> float:
    """The standard error of ``values.mean()`` when the values come in correlated clusters (episodes).

    The cluster-robust (sandwich) estimator: with ``S_g`` the sum of cluster ``g``'s values, ``n_g``
    its size, ``N`` the total and ``G`` the number of clusters,
    ``se^2 = G / (G - 1) * sum_g (S_g - n_g mean)^2 / N^2``. Transitions of one episode share its
    policy's states and are not independent, so the plain ``std / sqrt(N)`` would understate the
    noise of a batch mean. NaN with fewer than two clusters.

    Args:
        values: ``(N,)``. clusters: ``(N,)`` integer labels (any values).

    Example:
        >>> round(clustered_mean_stderr(torch.tensor([1.0, 1.0, 3.0, 3.0]), torch.tensor([0, 0, 1, 1])), 4)
        1.0
        >>> clustered_mean_stderr(torch.ones(3), torch.zeros(3, dtype=torch.long))
        nan
    """
    if values.ndim != 1 or clusters.shape != values.shape:
        raise ValueError(f"values {tuple(values.shape)} and clusters {tuple(clusters.shape)} must be 1-D and of one shape.")
    labels, index = torch.unique(clusters, return_inverse=True)
    groups = labels.numel()
    if groups < 2:
        return float("nan")
    values = values.double()
    mean = values.mean()
    sums = torch.zeros(groups, dtype=values.dtype, device=values.device).index_add_(0, index, values)
    sizes = torch.zeros(groups, dtype=values.dtype, device=values.device).index_add_(0, index, torch.ones_like(values))
    variance = groups / (groups - 1) * ((sums - sizes * mean) ** 2).sum() / values.numel() ** 2
    return float(variance.sqrt())


def _binom_cdf(k: int, n: int, p: float) -> float:
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 0.0
    log_p, log_q = math.log(p), math.log1p(-p)
    terms = [
        math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * log_p + (n - i) * log_q
        for i in range(k + 1)
    ]
    top = max(terms)
    return min(1.0, math.exp(top) * sum(math.exp(t - top) for t in terms))


def _bisect(fn, target: float, increasing: bool) -> float:
    lo, hi = 0.0, 1.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if (fn(mid) < target) == increasing:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def clopper_pearson(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper–Pearson) two-sided confidence interval of a binomial proportion.

    Example:
        >>> low, high = clopper_pearson(500, 500)
        >>> round(low, 4), high
        (0.9926, 1.0)
        >>> [round(x, 4) for x in clopper_pearson(5, 10)]
        [0.1871, 0.8129]
    """
    if not (isinstance(trials, int) and trials > 0 and isinstance(successes, int) and 0 <= successes <= trials):
        raise ValueError(
            f"clopper_pearson needs integers 0 <= successes <= trials and trials > 0, got "
            f"successes={successes!r}, trials={trials!r}."
        )
    if not 0 < confidence < 1:
        raise ValueError(f"confidence={confidence!r} must lie in (0, 1), e.g. 0.95.")
    alpha = 1.0 - confidence
    k, n = successes, trials
    # lower: P(X >= k | p) = alpha/2, i.e. 1 - cdf(k - 1) increasing in p.
    low = 0.0 if k == 0 else _bisect(lambda p: 1.0 - _binom_cdf(k - 1, n, p), alpha / 2, increasing=True)
    # upper: cdf(k | p) = alpha/2, decreasing in p.
    high = 1.0 if k == n else _bisect(lambda p: _binom_cdf(k, n, p), alpha / 2, increasing=False)
    return low, high


def unseen_probability(draws: int, confidence: float = 0.95) -> float:
    """The largest probability of an event that ``draws`` independent draws all missed, at ``confidence``.

    ``1 - (1 - confidence)^(1 / draws)``: the one-sided Clopper–Pearson upper limit for zero
    successes (about ``3 / draws`` at 95%). The sampled bounds add it for what their samples cannot
    see: a run that visits a state with a larger increase than the largest one measured, an S0 state
    with B above the largest one sampled.

    Example:
        >>> round(unseen_probability(200), 4), round(unseen_probability(8192), 6)
        (0.0149, 0.000366)
    """
    if not (isinstance(draws, int) and draws > 0):
        raise ValueError(f"draws={draws!r} must be a positive integer (the number of independent samples).")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence={confidence!r} must lie in (0, 1), e.g. 0.95.")
    return 1.0 - (1.0 - confidence) ** (1.0 / draws)
