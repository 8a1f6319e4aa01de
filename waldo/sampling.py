"""Point sampling: farthest-point sampling, Gumbel-top-k and Walker alias sampling without
replacement, and normalised inverse-distance interpolation.

Everything random takes a ``numpy.random.Generator``; the same seed gives the same indices.
Index arrays are int64 into the input point set.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from waldo.errors import WaldoError

__all__ = [
    "farthest_point_sampling",
    "weighted_farthest_point_sampling",
    "gumbel_top_k",
    "AliasTable",
    "alias_sample_without_replacement",
    "sample_without_replacement",
    "inverse_distance_interpolate",
    "pad_indices",
]


def pad_indices(indices: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Extend ``indices`` to length ``n`` by repeating random members (for clouds smaller than n).

    Tiny masks (a few dozen pixels) still produce fixed-size sets this way instead of being
    dropped, which is what SAM-6D does below 32 pixels.
    """
    indices = np.asarray(indices, dtype=np.int64)
    if len(indices) >= n:
        return indices[:n]
    if len(indices) == 0:
        raise WaldoError("cannot pad an empty index set; the point cloud has no points")
    extra = rng.choice(indices, size=n - len(indices), replace=True)
    return np.concatenate([indices, extra])


def _run_fps(points: np.ndarray, w2: np.ndarray | None, first: int, n: int) -> np.ndarray:
    from waldo._fps import fps_kernel  # compiled by numba on first use (~0.7 s; cached on disk after)

    x, y, z = (np.ascontiguousarray(points[:, k], dtype=np.float64) for k in range(3))
    chosen = np.empty(n, dtype=np.int64)
    fps_kernel(x, y, z, np.empty(0) if w2 is None else np.ascontiguousarray(w2, dtype=np.float64), int(first), chosen)
    return chosen


def farthest_point_sampling(
    points: np.ndarray, n: int, rng: np.random.Generator | None = None, start_index: int | None = None
) -> np.ndarray:
    """(n,) int64 indices of iterative farthest-point samples of ``points`` (N, 3).

    Starts at ``start_index``, or at a point drawn from ``rng``, or at index 0. When N < n all
    points are returned followed by random repeats (``pad_indices``), so the output size is fixed.
    Ties go to the lowest index.
    """
    points = np.asarray(points, dtype=np.float64)
    N = len(points)
    if N == 0:
        raise WaldoError("farthest_point_sampling got an empty point cloud")
    if N <= n:
        order = np.arange(N, dtype=np.int64)
        return pad_indices(order, n, rng if rng is not None else np.random.default_rng(0))
    if start_index is None:
        start_index = int(rng.integers(N)) if rng is not None else 0
    return _run_fps(points, None, start_index, n)


def weighted_farthest_point_sampling(
    points: np.ndarray, weights: np.ndarray, n: int, rng: np.random.Generator
) -> np.ndarray:
    """(n,) int64 distinct indices: farthest-point sampling with each point's distance to the
    chosen set scaled by its weight (next = argmax w_i * min_j |p_i - p_j|).

    A draw proportional to the weights clumps (repeats nothing, but leaves holes where the random
    draw happened to thin out); this keeps farthest-point coverage and still skips low-weight
    regions until the high-weight ones are covered at a spacing w times finer. Uniform weights give
    plain farthest-point sampling. The first point is drawn from ``rng`` proportional to the
    weights. Fewer than n points: all of them, then random repeats (``pad_indices``).
    """
    points = np.asarray(points, dtype=np.float64)
    w = _check_probs(weights)
    if len(w) != len(points):
        raise WaldoError(f"weighted_farthest_point_sampling: {len(w)} weights for {len(points)} points")
    N = len(points)
    if N <= n:
        return pad_indices(np.arange(N, dtype=np.int64), n, rng)
    w2 = (w / w.max()) ** 2  # the criterion on squared distances
    first = int(rng.choice(N, p=w / w.sum()))
    return _run_fps(points, w2, first, n)


def _check_probs(probs: np.ndarray) -> np.ndarray:
    p = np.asarray(probs, dtype=np.float64)
    if p.ndim != 1 or len(p) == 0:
        raise WaldoError(f"sampling weights must be a non-empty 1-D array, got shape {p.shape}")
    if not np.all(np.isfinite(p)) or (p < 0).any():
        raise WaldoError("sampling weights must be finite and non-negative")
    if p.sum() <= 0:
        raise WaldoError("sampling weights sum to zero; at least one point must have positive weight")
    return p


def gumbel_top_k(probs: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """(k,) int64 indices drawn without replacement with probability proportional to ``probs``.

    Gumbel-top-k (Kool et al. 2019): the top k of log p_i + Gumbel noise is an exact sample of
    successive sampling without replacement (Plackett-Luce). Zero-weight items are drawn only
    after every positive-weight item. ``k`` larger than the number of items raises.
    """
    p = _check_probs(probs)
    if k > len(p):
        raise WaldoError(f"cannot draw {k} items without replacement from {len(p)}; use pad_indices")
    with np.errstate(divide="ignore"):
        logp = np.log(p)
    keys = logp + rng.gumbel(size=len(p))
    keys[~np.isfinite(keys)] = -np.inf
    if k == len(p):
        return np.argsort(-keys, kind="stable").astype(np.int64)
    top = np.argpartition(-keys, k - 1)[:k]
    if np.isinf(keys[top]).any():  # ran past the positive-weight items: fill with zero-weight ones
        pos = top[np.isfinite(keys[top])]
        rest = np.setdiff1d(np.arange(len(p)), pos)
        top = np.concatenate([pos, rng.choice(rest, size=k - len(pos), replace=False)])
    return top[np.argsort(-keys[top], kind="stable")].astype(np.int64)


class AliasTable:
    """Walker-Vose alias table: O(1) draws with replacement from a discrete distribution.

    ``prob``/``alias`` are (N,) arrays: pick a column i uniformly, keep it with probability
    ``prob[i]``, otherwise take ``alias[i]``.
    """

    def __init__(self, weights: np.ndarray) -> None:
        p = _check_probs(weights)
        n = len(p)
        scaled = p * (n / p.sum())
        self.prob = np.ones(n, dtype=np.float64)
        self.alias = np.arange(n, dtype=np.int64)
        small = [i for i in range(n) if scaled[i] < 1.0]
        large = [i for i in range(n) if scaled[i] >= 1.0]
        while small and large:
            s = small.pop()
            g = large.pop()
            self.prob[s] = scaled[s]
            self.alias[s] = g
            scaled[g] = scaled[g] + scaled[s] - 1.0
            (small if scaled[g] < 1.0 else large).append(g)
        # leftovers are 1 up to rounding
        for i in small + large:
            self.prob[i] = 1.0
            self.alias[i] = i

    def __len__(self) -> int:
        return len(self.prob)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n,) int64 i.i.d. draws (with replacement)."""
        cols = rng.integers(len(self.prob), size=n)
        keep = rng.random(n) < self.prob[cols]
        return np.where(keep, cols, self.alias[cols]).astype(np.int64)

    def probabilities(self) -> np.ndarray:
        """(N,) the distribution the table encodes (for checks)."""
        n = len(self.prob)
        out = self.prob / n
        np.add.at(out, self.alias, (1.0 - self.prob) / n)
        return out


def alias_sample_without_replacement(probs: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """(k,) int64 indices without replacement, proportional to ``probs``, via alias-table draws.

    i.i.d. draws from the alias table with repeats discarded give exactly successive sampling
    without replacement (the same law as Gumbel-top-k). When repeats dominate (most mass already
    drawn) the table is rebuilt over the remaining items, so the cost stays near O(k).
    """
    p = _check_probs(probs)
    if k > len(p):
        raise WaldoError(f"cannot draw {k} items without replacement from {len(p)}; use pad_indices")
    positive = np.flatnonzero(p > 0)
    if k > len(positive):  # all positive-weight items, then zero-weight ones uniformly
        first = alias_sample_without_replacement(p, len(positive), rng) if len(positive) else np.zeros(0, np.int64)
        rest = np.setdiff1d(np.arange(len(p)), first)
        return np.concatenate([first, rng.choice(rest, size=k - len(first), replace=False)]).astype(np.int64)
    chosen: list[int] = []
    taken = np.zeros(len(p), dtype=bool)
    remaining = positive
    table = AliasTable(p[remaining])
    while len(chosen) < k:
        need = k - len(chosen)
        draws = remaining[table.sample(2 * need + 8, rng)]
        fresh = 0
        for idx in draws:
            if not taken[idx]:
                taken[idx] = True
                chosen.append(int(idx))
                fresh += 1
                if len(chosen) == k:
                    break
        if len(chosen) < k and fresh < need // 4 + 1:
            remaining = np.flatnonzero((p > 0) & ~taken)
            table = AliasTable(p[remaining])
    return np.asarray(chosen, dtype=np.int64)


def sample_without_replacement(
    probs: np.ndarray, k: int, rng: np.random.Generator, method: str = "gumbel"
) -> np.ndarray:
    """Dispatch: ``method`` is "gumbel" (Gumbel-top-k) or "alias" (Walker alias + rejection).

    When k exceeds the number of items, all items are drawn and the rest padded by repeats.
    """
    n = len(probs)
    take = min(k, n)
    if method == "gumbel":
        idx = gumbel_top_k(probs, take, rng)
    elif method == "alias":
        idx = alias_sample_without_replacement(probs, take, rng)
    else:
        raise WaldoError(f"unknown sampling method {method!r}; expected 'gumbel' or 'alias'")
    return pad_indices(idx, k, rng)


def inverse_distance_interpolate(
    query: np.ndarray, anchors: np.ndarray, values: np.ndarray, k: int = 3, eps: float = 1e-8
) -> np.ndarray:
    """Interpolate ``values`` (M,) or (M, C) given at ``anchors`` (M, 3) to ``query`` (N, 3).

    Weights are normalised INVERSE distances over the k nearest anchors,
    w_ij = (1/d_ij) / sum_l (1/d_il) (the paper's text; its Eq. 4 prints d_ij in the numerator).
    A query that coincides with an anchor takes that anchor's value.
    """
    anchors = np.asarray(anchors, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if len(anchors) == 0:
        raise WaldoError("inverse_distance_interpolate needs at least one anchor")
    k = min(k, len(anchors))
    dist, idx = cKDTree(anchors).query(np.asarray(query, dtype=np.float64), k=k)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    inv = 1.0 / (dist + eps)
    w = inv / inv.sum(axis=1, keepdims=True)
    if values.ndim == 1:
        return (w * values[idx]).sum(axis=1)
    return (w[..., None] * values[idx]).sum(axis=1)
