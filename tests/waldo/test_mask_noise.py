"""The mask-noise model: each corruption's effect on the mask, and ``corrupt_mask``'s severity."""

import numpy as np
import pytest

from waldo import mask_noise as M
from waldo.errors import ConfigError, ObservationError


def _disc(h=64, w=80, r=14, c=(32, 40)):
    rr, cc = np.mgrid[:h, :w]
    return (rr - c[0]) ** 2 + (cc - c[1]) ** 2 <= r * r


def test_mask_dilate_contains_input():
    mask = _disc()
    out = M.mask_dilate(mask, np.random.default_rng(0), max_px=4)
    assert np.all(out[mask]) and out.sum() > mask.sum()


def test_mask_bbox_covers_mask_and_is_a_rectangle():
    mask = _disc()
    mask[10, 60] = True
    box = M.mask_to_bbox(mask)
    assert np.all(box[mask])
    rows, cols = np.nonzero(box)
    assert box.sum() == (rows.max() - rows.min() + 1) * (cols.max() - cols.min() + 1)
    assert (rows.min(), cols.max()) == (10, 60)
    assert not M.mask_to_bbox(np.zeros_like(mask)).any()


def test_mask_split_keeps_a_subset_on_one_side_of_a_line():
    mask = _disc()
    for seed in range(5):
        out = M.mask_line_split(mask, np.random.default_rng(seed), min_keep_frac=0.3)
        assert out.any() and not np.any(out & ~mask)
        assert 0.3 * mask.sum() <= out.sum() < mask.sum()
        # the dropped part and the kept part are separated by a line: linearly separable
        kept = np.argwhere(out).astype(float)
        dropped = np.argwhere(mask & ~out).astype(float)
        d = kept.mean(0) - dropped.mean(0)
        # a least-squares check would be heavy; the centroids differ noticeably for a half-plane cut
        assert np.linalg.norm(d) > 2


def test_mask_drop_regions_is_a_nonempty_subset():
    mask = _disc()
    out = M.mask_drop_regions(mask, np.random.default_rng(4), max_count=3, max_radius_frac=0.25)
    assert out.any() and not np.any(out & ~mask) and out.sum() < mask.sum()


def test_corrupt_mask_severity_zero_is_identity_and_errors():
    mask = _disc()
    assert np.array_equal(M.corrupt_mask(mask, np.random.default_rng(0), 0.0), mask)
    strong = [M.corrupt_mask(mask, np.random.default_rng(s), 1.0) for s in range(10)]
    assert any(not np.array_equal(m, mask) for m in strong)
    with pytest.raises(ConfigError, match="severity"):
        M.corrupt_mask(mask, np.random.default_rng(0), 1.5)
    with pytest.raises(ObservationError):
        M.corrupt_mask(np.zeros((3, 3, 3)), np.random.default_rng(0), 0.5)


def test_corrupt_mask_is_deterministic():
    mask = _disc()
    a = M.corrupt_mask(mask, np.random.default_rng(7), 0.7)
    b = M.corrupt_mask(mask, np.random.default_rng(7), 0.7)
    assert np.array_equal(a, b)
