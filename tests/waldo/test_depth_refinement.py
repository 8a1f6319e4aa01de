"""Depth refinement (waldo.depth_refinement) and the waldo-icp preset that uses it."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.waldo.conftest import with_tiny_backbone
from waldo.config import PRESET_WEIGHTS, preset
from waldo.depth_refinement import icp_refine
from waldo.errors import WaldoError
from waldo.geometry import rotation_angle_deg
from waldo.pipeline import WaldoEstimator
from waldo.prior import model_reference
from waldo.train.samples import build_training_sample


@pytest.fixture(scope="module")
def sample(box_scene):
    return build_training_sample(
        box_scene.observation, box_scene.model, box_scene.R_gt, box_scene.t_gt_mm, preset("waldo"), np.random.default_rng(0)
    )


def test_icp_pulls_perturbed_poses_onto_the_surface_and_leaves_lost_ones(box_scene, sample):
    ref_pts, ref_nrm = model_reference(box_scene.model)
    off = Rotation.from_rotvec(np.radians(6.0) * np.array([0.6, 0.8, 0.0])).as_matrix()
    R0 = np.stack([off @ sample.R_gt, sample.R_gt])
    t0 = np.stack([sample.t_gt + [0.06, -0.04, 0.03], sample.t_gt + [30.0, 0.0, 0.0]])  # the second: far off
    R, t = icp_refine(R0, t0, sample.obs.points, sample.obs.normals, ref_pts, ref_nrm)
    assert rotation_angle_deg(R[0], sample.R_gt) < 1.5 and np.linalg.norm(t[0] - sample.t_gt) < 0.02
    np.testing.assert_allclose(R[1], R0[1])  # nothing to attach to: kept
    np.testing.assert_allclose(t[1], t0[1])
    R2, t2 = icp_refine(R0, t0, sample.obs.points, sample.obs.normals, ref_pts, ref_nrm)
    assert np.array_equal(R, R2) and np.array_equal(t, t2)  # deterministic
    with pytest.raises(ValueError, match="K, 3, 3"):
        icp_refine(R0[0], t0[0], sample.obs.points, sample.obs.normals, ref_pts, ref_nrm)


def test_waldo_icp_is_waldo_with_depth_refinement_on_waldo_weights(box_scene, monkeypatch, tmp_path):
    w, wi = preset("waldo"), preset("waldo-icp")
    assert wi.pipeline.depth_refinement and not w.pipeline.depth_refinement
    assert wi.replace(**{"pipeline.depth_refinement": False}).pipeline == w.pipeline and wi.matcher == w.matcher
    assert PRESET_WEIGHTS["waldo-icp"] == "waldo"
    with pytest.raises(WaldoError, match="depth_refinement"):
        wi.replace(**{"pipeline.pose_ranking": "confidence", "pipeline.refine_guard": False})
    cfg = with_tiny_backbone(wi.replace(**{"pipeline.hypotheses": 2, "pipeline.prior_hypothesis": True}))
    result = WaldoEstimator(cfg, weights="random", seed=1).estimate(box_scene.observation, box_scene.model)
    assert len(result) == 3 and "depth_refinement" in result[0].timings_s
    box_syms = [np.diag(d) for d in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))]
    assert min(rotation_angle_deg(result[0].R_cam_obj, box_scene.R_gt @ S) for S in box_syms) < 2.0
    assert np.linalg.norm(result[0].t_cam_obj_mm - box_scene.t_gt_mm) < 0.02 * box_scene.model.diameter_mm
