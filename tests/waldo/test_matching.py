"""Dense sampling: where the dense stage draws its points from the coarse stage's visibility."""

import numpy as np
import pytest

from waldo.config import preset
from waldo.errors import WaldoError


def test_dynamic_dense_sampling_concentrates_on_visible_points():
    from waldo.matching import select_dense

    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(2000, 3))
    visibility = (pts[:, 0] > 0.5).astype(float)  # a quarter of the cloud is visible
    for name, low, high in (("waldo", 0.8, 1.0), ("sam6d", 0.1, 0.4)):
        idx = select_dense(pts, visibility, 400, preset(name), np.random.default_rng(1))
        assert len(set(idx.tolist())) == 400  # without replacement
        assert low <= visibility[idx].mean() <= high, name


def test_visibility_power_sharpens_a_flat_but_informative_draw():
    """An under-confident token (visible points 0.6, occluded 0.4) barely tilts a draw proportional
    to visibility; a higher ``pipeline.visibility_power`` puts more of the sample on visible points."""
    from waldo.matching import select_dense

    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(4000, 3))
    visible = pts[:, 0] > 0.0
    visibility = np.where(visible, 0.6, 0.4)
    shares = []
    for power in (1.0, 4.0, 16.0):
        cfg = preset("waldo").replace(**{"pipeline.visibility_power": power, "pipeline.sampling_method": "gumbel"})
        idx = select_dense(pts, visibility, 500, cfg, np.random.default_rng(1))
        assert len(set(idx.tolist())) == 500
        shares.append(visible[idx].mean())
    assert shares[0] < shares[1] < shares[2]
    assert 0.5 < shares[0] < 0.7 and shares[2] > 0.95  # 0.6 : 0.4 -> 0.6^16 : 0.4^16 = 657 : 1


def test_visibility_power_must_be_positive():
    with pytest.raises(WaldoError, match="visibility_power"):
        preset("waldo").replace(**{"pipeline.visibility_power": 0.0})


def test_dynamic_dense_sampling_by_weighted_farthest_points():
    from waldo.matching import select_dense

    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(2000, 3))
    visibility = np.where(pts[:, 0] > 0.5, 0.9, 0.1)
    cfg = preset("waldo").replace(**{"pipeline.sampling_method": "fps", "pipeline.visibility_power": 2.0})
    idx = select_dense(pts, visibility, 300, cfg, np.random.default_rng(1))
    assert len(set(idx.tolist())) == 300
    assert visibility[idx].mean() > 0.7  # the visible quarter first, at 9x the spacing weight
    with pytest.raises(WaldoError, match="sampling_method"):
        preset("waldo").replace(**{"pipeline.sampling_method": "random"})
