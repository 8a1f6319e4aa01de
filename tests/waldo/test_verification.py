import numpy as np
import pytest

from waldo.verification import consistency_tolerance_mm, depth_consistency

_K = np.array([[500.0, 0.0, 160.0], [0.0, 500.0, 120.0], [0.0, 0.0, 1.0]])
_FLIP = np.diag([1.0, -1.0, -1.0])  # the plate's +z normal towards the camera
_T = np.array([0.0, 0.0, 500.0])


def _plate():
    g = np.linspace(-50.0, 50.0, 21)
    x, y = np.meshgrid(g, g)
    points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    return points, np.tile([0.0, 0.0, 1.0], (len(points), 1))


def _scene(occluded_left=False):
    """A 100 mm plate 500 mm in front of the camera, a table at 800 mm; optionally an occluder
    at 300 mm over the image's left half. Returns depth_m, the plate's visible mask."""
    v, u = np.mgrid[0:240, 0:320]
    on_plate = (np.abs((u - 160) / 500.0 * 500.0) <= 50) & (np.abs((v - 120) / 500.0 * 500.0) <= 50)
    depth_mm = np.where(on_plate, 500.0, 800.0)
    mask = on_plate.copy()
    if occluded_left:
        depth_mm[:, :160] = 300.0
        mask[:, :160] = False
    return (depth_mm / 1000.0).astype(np.float32), mask


def _score(R, t, depth_m, mask):
    pts, nrm = _plate()
    return depth_consistency(R[None], t[None], pts, nrm, depth_m, _K, mask, consistency_tolerance_mm(141.0))[0]


def test_the_true_pose_agrees_and_a_pose_in_front_of_the_surface_does_not():
    depth, mask = _scene()
    assert _score(_FLIP, _T, depth, mask) > 0.95
    # 60 mm closer: the camera saw the plate (and the table) through where this pose puts it
    assert _score(_FLIP, _T - [0, 0, 60.0], depth, mask) < 0.05
    # shifted sideways off the mask: the table is seen through it
    assert _score(_FLIP, _T + [80.0, 0, 0], depth, mask) < 0.3


def test_occluded_surface_counts_for_nothing():
    depth, mask = _scene(occluded_left=True)
    # half the plate hides behind the occluder: the visible half alone decides
    assert _score(_FLIP, _T, depth, mask) > 0.95
    # pushed behind everything it projects onto: nothing is seen, so nothing agrees
    assert _score(_FLIP, _T + [0, 0, 400.0], depth, mask) == 0.0


def test_back_faces_outside_the_image_and_invalid_depth():
    depth, mask = _scene()
    pts, nrm = _plate()
    # turned away from the camera: no camera-facing point, score 0
    assert _score(np.eye(3), _T, depth, mask) == 0.0
    # projected outside the image: contradicts (the camera would have seen it), score 0
    assert _score(_FLIP, _T + [2000.0, 0, 0], depth, mask) == 0.0
    # NaN / zero depth is neutral, not agreement
    holes = depth.copy()
    holes[:, 160:] = np.nan
    holes[:, :100] = 0.0
    assert _score(_FLIP, _T, holes, mask) == pytest.approx(1.0)
    many = depth_consistency(np.stack([_FLIP, _FLIP]), np.stack([_T, _T - [0, 0, 60.0]]), pts, nrm, depth, _K, mask, 7.0)
    assert many.shape == (2,) and many[0] > 0.95 > 0.05 > many[1]


def test_tolerance_is_five_percent_of_the_diameter_at_least_five_mm():
    assert consistency_tolerance_mm(40.0) == 5.0
    assert consistency_tolerance_mm(300.0) == pytest.approx(15.0)


def test_occluded_surface_the_network_sees_counts_against_the_pose():
    """behind_weights (the occlusion tokens' P(visible) x a weight): occluded points count as that
    fraction of a contradiction; zero weights are the plain check."""
    depth, mask = _scene(occluded_left=True)
    pts, nrm = _plate()
    tol = consistency_tolerance_mm(141.0)

    def score(weights):
        return depth_consistency(_FLIP[None], _T[None], pts, nrm, depth, _K, mask, tol, weights)[0]

    plain = score(None)
    assert plain > 0.95 and score(np.zeros(len(pts))) == pytest.approx(plain)
    hidden = (pts[:, 0] < 0)  # the left half lies behind the occluder: neutral in the plain check
    seen_as_visible = score(hidden.astype(float))  # the network says every hidden point is visible
    n_agree = (~hidden & (pts[:, 0] > 0)).sum()
    assert seen_as_visible < 0.7 and seen_as_visible == pytest.approx(n_agree / (n_agree + hidden.sum()), abs=0.05)
    assert plain > score(0.5 * hidden) > seen_as_visible
    with pytest.raises(ValueError, match="behind_weights"):
        score(np.full(len(pts), 1.5))
