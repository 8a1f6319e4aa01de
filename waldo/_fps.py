"""The compiled loop of farthest-point sampling (``waldo.sampling``), kept in a module of its own so
that importing ``waldo.sampling`` does not import numba (~0.4 s) until a sample is drawn."""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["fps_kernel"]


@numba.njit(cache=True, nogil=True)
def fps_kernel(x: np.ndarray, y: np.ndarray, z: np.ndarray, w2: np.ndarray, first: int, out: np.ndarray) -> None:
    """Farthest-point sampling into ``out`` from index ``first``: next = the first arg-max of
    w2_i * min_j |p_i - p_j|^2 (``w2`` empty: unweighted).

    Compiled because the loop is inherently sequential (n steps over N points) and numpy's
    per-call overhead dominated it (512 of 4,096 points: 10.9 ms, compiled 2.3 ms). The arithmetic is
    numpy's, in the same order (dx^2 + dy^2, + dz^2, then the product with the weight), with no
    fast-math, so the samples are those of the vectorised loop it replaced, ties included.
    """
    N, n = len(x), len(out)
    weighted = len(w2) > 0
    min_d2 = np.empty(N)
    nxt = first
    for k in range(n):
        if k > 0:
            best, nxt = -1.0, 0
            if weighted:
                for j in range(N):
                    v = min_d2[j] * w2[j]
                    if v > best:
                        best, nxt = v, j
            else:
                for j in range(N):
                    if min_d2[j] > best:
                        best, nxt = min_d2[j], j
        out[k] = nxt
        for j in range(N):  # a separate pass (branch-free, vectorised) keeps the minimum distances
            dx, dy, dz = x[j] - x[nxt], y[j] - y[nxt], z[j] - z[nxt]
            d2 = dx * dx + dy * dy + dz * dz
            min_d2[j] = d2 if k == 0 else min(d2, min_d2[j])
