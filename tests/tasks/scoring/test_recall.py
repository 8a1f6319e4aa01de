import dataclasses
import logging
import math

import numpy as np
import pytest
from pose_fixtures import POSE_H, POSE_K, POSE_W, make_gt, render_test_depth
from scipy.spatial.transform import Rotation

from tasks.errors import TasksError
from tasks.scoring.recall import (
    InstanceScore,
    ScoredPose,
    ScoringImage,
    greedy_match,
    mspd_thresholds_px,
    pose_correctness,
    score_image,
    score_poses,
    summarize,
    visibility_decile,
)


def _est(image, gt, score=1.0, dR=None, dt=(0.0, 0.0, 0.0), obj_id=None):
    R = gt.R_cam_obj if dR is None else dR @ gt.R_cam_obj
    return ScoredPose(
        image.scene_id,
        image.im_id,
        gt.obj_id if obj_id is None else obj_id,
        score,
        R,
        gt.t_cam_obj_mm + np.asarray(dt),
    )


def test_ground_truth_estimates_give_recall_one_everywhere(pose_image, pose_models, pose_renderer):
    ests = [_est(pose_image, gt) for gt in pose_image.gts]
    scores = score_poses([pose_image], ests, pose_models, pose_renderer)
    assert scores.n_targets == 2
    for recall in (scores.recall_vsd, scores.recall_mssd, scores.recall_mspd):
        np.testing.assert_array_equal(recall, 1.0)
    assert scores.ar == scores.uar == 1.0
    assert [d.count for d in scores.per_decile] == [0, 0, 0, 1, 0, 0, 0, 0, 0, 1]
    assert scores.empty_deciles == (0, 1, 2, 4, 5, 6, 7, 8)
    assert scores.per_decile[3].ar == 1.0 and scores.per_decile[0].ar is None


def test_symmetric_object_turned_by_its_symmetry_is_correct(pose_image, pose_models, pose_renderer):
    cyl_gt = pose_image.gts[1]
    turn = (
        cyl_gt.R_cam_obj @ Rotation.from_rotvec([0, 0, 1.0]).as_matrix() @ cyl_gt.R_cam_obj.T
    )  # about its own axis
    est = _est(pose_image, cyl_gt, dR=turn)
    (inst,) = [s for s in score_image(pose_image, [est], pose_models, pose_renderer) if s.obj_id == 2]
    assert inst.mssd_correct.all() and inst.mspd_correct.all()
    assert inst.vsd_correct.mean() > 0.95  # the rendered surface is the same up to facets


def test_missing_estimates_are_misses_and_extra_estimates_are_ignored(pose_image, pose_models, pose_renderer):
    box_gt, cyl_gt = pose_image.gts
    good_box = _est(pose_image, box_gt, score=0.5)
    bad_box = _est(pose_image, box_gt, score=0.9, dt=(80.0, 0.0, 0.0))  # top-scored and wrong
    # only one box instance -> only the top-scored box estimate is evaluated; no cylinder estimate
    scores = score_poses([pose_image], [good_box, bad_box], pose_models, pose_renderer)
    assert scores.ar_mssd == 0.0 and scores.ar_mspd == 0.0
    # the good one alone: box correct, cylinder missing -> recall 1/2 at every threshold
    scores = score_poses([pose_image], [good_box], pose_models, pose_renderer)
    np.testing.assert_array_equal(scores.recall_mssd, 0.5)
    np.testing.assert_array_equal(scores.recall_vsd, 0.5)
    box_score, cyl_score = scores.instances
    assert box_score.correctness == 1.0 and cyl_score.correctness == 0.0 and not cyl_score.has_estimate
    assert scores.ar == pytest.approx(np.mean([i.correctness for i in scores.instances]))


def test_estimates_for_other_images_or_objects_are_ignored(pose_image, pose_models, pose_renderer, caplog):
    ests = [_est(pose_image, gt) for gt in pose_image.gts]
    stray = dataclasses.replace(ests[0], im_id=99)
    with caplog.at_level(logging.WARNING):
        scores = score_poses([pose_image], [*ests, stray], pose_models, pose_renderer)
    assert scores.ar == 1.0 and "not in the dataset" in caplog.text
    # targets restricted to the cylinder: the box no longer counts
    only_cyl = dataclasses.replace(pose_image, target_obj_ids=(2,))
    scores = score_poses([only_cyl], ests[1:], pose_models, pose_renderer)
    assert scores.n_targets == 1 and scores.ar == 1.0


def test_matching_is_redone_per_threshold():
    # estimate A (higher score) is closest to gt0; B fits gt0 better than A but gt1 badly
    errors = np.array([[1.0, 9.0], [0.5, 1.5]])
    matched = greedy_match(errors, np.array([0.8, 1.2, 2.0]))
    # 0.8: A matches nothing, so B takes gt0; 1.2: A takes gt0, B has nothing below; 2.0: both
    np.testing.assert_array_equal(matched, [[True, True, True], [False, False, True]])
    # errors exactly at the threshold do not count
    np.testing.assert_array_equal(greedy_match(np.array([[1.0]]), np.array([1.0, 1.0001])), [[False, True]])


def test_two_instances_of_one_object_are_matched_one_to_one(pose_models, pose_renderer):
    R = np.eye(3)
    gts = (make_gt(1, R, [-70.0, 0.0, 600.0], 0.9), make_gt(1, R, [70.0, 0.0, 600.0], 0.9))
    image = ScoringImage(1, 0, POSE_K.copy(), render_test_depth(pose_renderer, pose_models, gts), gts)
    # two estimates on the same instance: only one can match it; the other instance is missed
    dup = [_est(image, gts[0], score=0.9), _est(image, gts[0], score=0.8, dt=(1.0, 0, 0))]
    scores = score_poses([image], dup, pose_models, pose_renderer)
    np.testing.assert_array_equal(scores.recall_mssd, 0.5)
    both = [_est(image, gts[1], score=0.9), _est(image, gts[0], score=0.8)]
    assert score_poses([image], both, pose_models, pose_renderer).ar == 1.0


def test_decile_edges():
    assert visibility_decile(0.0) == 0
    assert visibility_decile(0.0999) == 0
    assert visibility_decile(0.1) == 1
    assert visibility_decile(0.3) == 3 and visibility_decile(0.7) == 7 and visibility_decile(0.6) == 6
    assert visibility_decile(0.9999) == 9
    assert visibility_decile(1.0) == 9 and visibility_decile(0.95) == 9
    with pytest.raises(TasksError, match="outside"):
        visibility_decile(1.5)
    with pytest.raises(TasksError, match="visib_fract"):
        visibility_decile(float("nan"))


def test_detection_bins_with_the_pose_rule():
    # one rule: mAPD / mARD deciles are the UAR deciles (tasks.scoring.detection keeps no copy)
    from tasks.scoring import detection, recall

    assert detection.visibility_decile is recall.visibility_decile
    assert not hasattr(detection, "decile_index") and not hasattr(detection, "NUM_DECILES")


@pytest.mark.parametrize("k", range(1, 10))
def test_decile_boundaries_within_float_rounding(k):
    # a visible fraction of exactly k/10, however it was computed, opens decile k: a pixel ratio
    # (what sim_scenes writes), the JSON decimal, and arithmetic that lands one ulp below the edge
    # (1 - 0.9 = 0.09999999999999998: a plain floor(v * 10) puts it in decile 0)
    for v in (k / 10, (k * 48) / 480, k * 0.1, 1 - (10 - k) / 10, math.nextafter(k / 10, 0.0)):
        assert visibility_decile(v) == k, v
    # one pixel short of the edge, at any image size up to 640 x 480, is still the decile below
    for px_all in (10, 480, 4810, 640 * 480):
        px_visib = k * px_all // 10
        if px_visib * 10 == k * px_all:
            assert visibility_decile(px_visib / px_all) == k
        assert visibility_decile((px_visib - 1) / px_all) == k - 1


def _instance(visib, correct):
    return InstanceScore(
        scene_id=1,
        im_id=0,
        gt_id=0,
        obj_id=1,
        visib_fract=visib,
        vsd_correct=np.full((10, 10), correct),
        mssd_correct=np.full(10, correct),
        mspd_correct=np.full(10, correct),
        has_estimate=True,
    )


def test_uar_weights_deciles_equally_and_skips_empty_ones():
    # nine easy correct targets at 0.95, one hard miss at 0.05
    instances = [_instance(0.95, True) for _ in range(9)] + [_instance(0.05, False)]
    scores = summarize(instances, "uar")
    assert scores.ar == pytest.approx(0.9)
    assert scores.uar == pytest.approx(0.5)  # (1.0 + 0.0) / 2 non-empty deciles
    assert scores.empty_deciles == (1, 2, 3, 4, 5, 6, 7, 8)
    payload = scores.to_json()
    assert len(payload["per_decile"]) == 10 and payload["per_decile"][4]["ar"] is None
    assert payload["per_decile"][0]["count"] == 1 and payload["per_decile"][9]["ar_vsd"] == 1.0
    with pytest.raises(TasksError, match="no targets"):
        summarize([], "uar")


def test_bop19_preset_drops_targets_under_ten_percent(pose_models, pose_renderer):
    R = np.eye(3)
    gts = (make_gt(1, R, [-70.0, 0.0, 600.0], 0.05), make_gt(2, R, [70.0, 0.0, 600.0], 0.1))
    image = ScoringImage(1, 0, POSE_K.copy(), render_test_depth(pose_renderer, pose_models, gts), gts)
    ests = [_est(image, gts[1])]
    uar = score_poses([image], ests, pose_models, pose_renderer, preset="uar")
    bop19 = score_poses([image], ests, pose_models, pose_renderer, preset="bop19")
    assert uar.n_targets == 2 and uar.ar == 0.5 and uar.uar == 0.5
    assert bop19.n_targets == 1 and bop19.ar == 1.0 and 0 in bop19.empty_deciles
    assert bop19.per_decile[1].count == 1  # 0.1 is in the second decile
    with pytest.raises(TasksError, match="unknown"):
        score_poses([image], ests, pose_models, pose_renderer, preset="bop18")


def test_mspd_thresholds_scale_with_width():
    np.testing.assert_allclose(mspd_thresholds_px(640), np.arange(5, 51, 5))
    np.testing.assert_allclose(mspd_thresholds_px(320), np.arange(5, 51, 5) / 2)


def test_pose_correctness_is_the_gym_reward(pose_image, pose_models, pose_renderer):
    gt = pose_image.gts[0]
    model = pose_models[1]
    perfect = pose_correctness(
        gt.R_cam_obj, gt.t_cam_obj_mm, gt, model, POSE_K, pose_image.depth_m, pose_renderer
    )
    assert perfect.correctness == 1.0 and perfect.mssd_mm < 1e-9
    # 10 mm sideways: diameter ~99 mm, so MSSD passes thresholds from 0.15 x diameter upwards
    off = pose_correctness(
        gt.R_cam_obj, gt.t_cam_obj_mm + [10.0, 0, 0], gt, model, POSE_K, pose_image.depth_m, pose_renderer
    )
    assert off.mssd_mm == pytest.approx(10.0)
    assert off.ar_mssd == pytest.approx(np.mean(10.0 < np.arange(0.05, 0.51, 0.05) * model.diameter_mm))
    assert 0.0 < off.correctness < 1.0
    gone = pose_correctness(
        gt.R_cam_obj, gt.t_cam_obj_mm + [400.0, 0, 0], gt, model, POSE_K, pose_image.depth_m, pose_renderer
    )
    assert gone.correctness == 0.0
    assert POSE_W == pose_image.width and POSE_H == pose_image.height
