import numpy as np
import pytest

from waldo.errors import WaldoError
from waldo.sampling import (
    AliasTable,
    alias_sample_without_replacement,
    farthest_point_sampling,
    gumbel_top_k,
    inverse_distance_interpolate,
    sample_without_replacement,
)

PROBS = np.array([0.4, 0.25, 0.15, 0.1, 0.05, 0.03, 0.02])


def _successive_inclusion(p, k):
    """Exact inclusion probabilities of successive sampling without replacement (brute force)."""
    from itertools import permutations

    incl = np.zeros(len(p))
    for seq in permutations(range(len(p)), k):
        prob, left = 1.0, 1.0
        for i in seq:
            prob *= p[i] / left
            left -= p[i]
        incl[list(seq)] += prob
    return incl


@pytest.mark.parametrize("sampler", [gumbel_top_k, alias_sample_without_replacement])
def test_draws_without_replacement_follow_the_probabilities(sampler):
    rng = np.random.default_rng(0)
    n_trials, k = 4000, 3
    first = np.zeros(len(PROBS))
    incl = np.zeros(len(PROBS))
    for _ in range(n_trials):
        idx = sampler(PROBS, k, rng)
        assert len(set(idx.tolist())) == k  # without replacement
        first[idx[0]] += 1
        incl[idx] += 1
    # the first draw is a plain draw from p; inclusion follows successive sampling
    se_first = np.sqrt(PROBS * (1 - PROBS) / n_trials)
    assert np.all(np.abs(first / n_trials - PROBS) < 4 * se_first + 1e-3)
    expected = _successive_inclusion(PROBS, k)
    se_incl = np.sqrt(expected * (1 - expected) / n_trials)
    assert np.all(np.abs(incl / n_trials - expected) < 4 * se_incl + 1e-3)


def test_gumbel_top_k_is_seeded_and_rejects_oversized_draws():
    p = np.random.default_rng(1).random(50)
    a = gumbel_top_k(p, 20, np.random.default_rng(5))
    b = gumbel_top_k(p, 20, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    with pytest.raises(WaldoError):
        gumbel_top_k(p, 51, np.random.default_rng(0))
    with pytest.raises(WaldoError):
        gumbel_top_k(-p, 3, np.random.default_rng(0))


def test_zero_weight_items_come_last():
    p = np.array([0.0, 1.0, 0.0, 2.0, 0.0])
    for sampler in (gumbel_top_k, alias_sample_without_replacement):
        idx = sampler(p, 4, np.random.default_rng(2))
        assert set(idx[:2].tolist()) == {1, 3} and len(set(idx.tolist())) == 4


def test_alias_table_encodes_the_distribution_exactly():
    rng = np.random.default_rng(3)
    w = rng.random(37) ** 3
    table = AliasTable(w)
    np.testing.assert_allclose(table.probabilities(), w / w.sum(), atol=1e-12)
    draws = table.sample(200_000, rng)
    freq = np.bincount(draws, minlength=37) / len(draws)
    p = w / w.sum()
    assert np.all(np.abs(freq - p) < 5 * np.sqrt(p * (1 - p) / len(draws)) + 1e-4)


def test_sample_without_replacement_pads_small_sets():
    idx = sample_without_replacement(np.ones(5), 12, np.random.default_rng(0), method="alias")
    assert len(idx) == 12 and set(idx.tolist()) == set(range(5))


def test_inverse_distance_interpolation():
    anchors = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]])
    values = np.array([1.0, 5.0, 9.0])
    # at an anchor: its value
    np.testing.assert_allclose(inverse_distance_interpolate(anchors, anchors, values, k=3), values, atol=1e-6)
    # a constant field stays constant; the nearer anchor dominates (inverse weights)
    q = np.array([[0.1, 0.0, 0.0]])
    assert np.isclose(inverse_distance_interpolate(q, anchors, np.full(3, 2.0), k=3)[0], 2.0)
    v = inverse_distance_interpolate(q, anchors[:2], values[:2], k=2)[0]
    np.testing.assert_allclose(v, (1.0 / 0.1 * 1.0 + 1.0 / 0.9 * 5.0) / (1.0 / 0.1 + 1.0 / 0.9))
    # vector values
    out = inverse_distance_interpolate(q, anchors, np.eye(3), k=3)
    assert out.shape == (1, 3) and np.isclose(out.sum(), 1.0) and out[0, 0] > 0.8


def test_farthest_point_sampling_spreads_points():
    rng = np.random.default_rng(4)
    pts = np.concatenate([rng.normal(size=(500, 3)) * 0.01, [[10.0, 0, 0]], [[-10.0, 0, 0]]])
    idx = farthest_point_sampling(pts, 3, start_index=0)
    assert {500, 501} <= set(idx.tolist())
    assert len(farthest_point_sampling(pts[:2], 5, rng)) == 5


def test_farthest_point_sampling_picks_the_farthest_point_every_step():
    # the definition, step by step: each sample is the point farthest from all earlier ones (ties
    # broken by the lowest index, as argmax); the fast per-axis loop must give exactly this
    rng = np.random.default_rng(11)
    pts = rng.normal(size=(700, 3)).astype(np.float32) * np.float32(0.4)
    idx = farthest_point_sampling(pts, 90, np.random.default_rng(3))
    p = pts.astype(np.float64)
    min_d2 = ((p - p[idx[0]]) ** 2).sum(1)
    for k in range(1, len(idx)):
        assert idx[k] == int(np.argmax(min_d2))
        min_d2 = np.minimum(min_d2, ((p - p[idx[k]]) ** 2).sum(1))
    assert len(set(idx.tolist())) == 90


def test_weighted_farthest_point_sampling_covers_the_high_weight_region_evenly():
    from waldo.sampling import gumbel_top_k, weighted_farthest_point_sampling

    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(3000, 3))
    weights = np.where(pts[:, 0] > 0.0, 1.0, 0.01)
    idx = weighted_farthest_point_sampling(pts, weights, 300, np.random.default_rng(1))
    assert idx.dtype == np.int64 and len(set(idx.tolist())) == 300
    assert (pts[idx, 0] > 0.0).mean() > 0.95  # low-weight points wait until the rest is 100x denser
    drawn = gumbel_top_k(weights, 300, np.random.default_rng(1))

    def largest_hole(sample):  # the farthest high-weight point from the sample
        from scipy.spatial import cKDTree

        return cKDTree(pts[sample]).query(pts[pts[:, 0] > 0.0])[0].max()

    assert largest_hole(idx) < 0.8 * largest_hole(drawn)  # coverage a proportional draw lacks
    same = weighted_farthest_point_sampling(pts, weights, 300, np.random.default_rng(1))
    assert np.array_equal(idx, same)
    flat = weighted_farthest_point_sampling(pts, np.ones(3000), 300, np.random.default_rng(1))
    assert np.array_equal(flat, farthest_point_sampling(pts, 300, start_index=int(flat[0])))  # equal weights: plain FPS
    padded = weighted_farthest_point_sampling(pts[:10], weights[:10], 16, np.random.default_rng(1))
    assert len(padded) == 16 and set(padded.tolist()) == set(range(10))
    with pytest.raises(WaldoError, match="weights"):
        weighted_farthest_point_sampling(pts, weights[:5], 10, rng)


@pytest.mark.parametrize("weighted", [False, True])
def test_farthest_point_samples_follow_the_definition_with_ties_and_duplicates(weighted):
    # coordinates on a coarse grid: many equal distances and repeated points, where the compiled
    # loop must still break ties by the lowest index, as numpy's argmax does
    from waldo.sampling import weighted_farthest_point_sampling

    rng = np.random.default_rng(2)
    pts = np.round(rng.normal(size=(900, 3)), 1)
    pts[::7] = pts[0]
    w = np.round(rng.random(900), 1) + 0.05
    if weighted:
        idx = weighted_farthest_point_sampling(pts, w, 200, np.random.default_rng(5))
    else:
        idx = farthest_point_sampling(pts, 200, np.random.default_rng(5))
    w2 = (w / w.max()) ** 2 if weighted else np.ones(900)
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]

    def d2(i):
        return (x - x[i]) ** 2 + (y - y[i]) ** 2 + (z - z[i]) ** 2

    min_d2 = d2(idx[0])
    for k in range(1, len(idx)):
        assert idx[k] == int(np.argmax(min_d2 * w2)), k
        min_d2 = np.minimum(min_d2, d2(idx[k]))
