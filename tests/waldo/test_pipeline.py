import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from tests.waldo.conftest import with_tiny_backbone
from waldo.config import preset
from waldo.errors import ObservationError, WaldoError, WeightsError
from waldo.geometry import rotation_angle_deg
from waldo.pipeline import AssignmentQuery, WaldoEstimator
from waldo.types import Estimator, NoEstimate, Observation


def _with(obs: Observation, **changes) -> Observation:
    return Observation(**{**obs.__dict__, **changes})


def true_correspondence_oracle(R_gt, t_gt_mm, threshold=0.15):
    """Logits that encode the exact nearest-neighbour correspondences under the GT pose."""

    def oracle(q: AssignmentQuery) -> torch.Tensor:
        out = []
        for pts_o, pts_m in zip(q.obs_points.double(), q.model_points.double(), strict=True):
            p_mm = pts_o.numpy() * q.radius_mm + q.centroid_mm
            in_model = (p_mm - t_gt_mm) @ R_gt / q.radius_mm
            d_o, j = cKDTree(pts_m.numpy()).query(in_model)
            d_m, _ = cKDTree(in_model).query(pts_m.numpy())
            L = torch.zeros(len(pts_o) + 1, len(pts_m) + 1, dtype=torch.float64)
            fg = d_o < threshold
            rows = np.flatnonzero(fg)
            L[rows + 1, j[rows] + 1] = 50.0
            L[np.flatnonzero(~fg) + 1, 0] = 50.0
            L[0, np.flatnonzero(d_m >= threshold) + 1] = 50.0
            out.append(L)
        return torch.stack(out).float()

    return oracle


@pytest.mark.parametrize(
    "name, changes",
    [
        ("waldo", {"pipeline.hypotheses": 2}),  # dynamic sampling, Gumbel-top-k
        ("waldo", {"pipeline.hypotheses": 2, "pipeline.sampling_method": "alias"}),
        ("waldo", {"pipeline.hypotheses": 2, "pipeline.pose_ranking": "confidence", "pipeline.refine_guard": False}),
        ("waldo", {"pipeline.hypotheses": 2, "pipeline.pose_ranking": "fit"}),
        ("waldo", {"pipeline.hypotheses": 2, "pipeline.fit_score": "eq3_depth", "pipeline.prior_free_pass": True}),
        ("sam6d", {}),  # uniform (farthest-point) dense sampling, one hypothesis
    ],
)
def test_true_correspondences_recover_the_pose(box_scene, name, changes):
    cfg = with_tiny_backbone(preset(name).replace(**{**changes, "matcher.dense_points": 2048}))
    est = WaldoEstimator(cfg, weights="random", assignment_override=true_correspondence_oracle(box_scene.R_gt, box_scene.t_gt_mm))
    result = est.estimate(box_scene.observation, box_scene.model)
    assert isinstance(result, list) and len(result) == cfg.pipeline.hypotheses
    best = result[0]
    assert np.linalg.norm(best.t_cam_obj_mm - box_scene.t_gt_mm) < 1.0
    assert rotation_angle_deg(best.R_cam_obj, box_scene.R_gt) < 0.1
    assert best.score > 0.5


@pytest.fixture(scope="module")
def estimators():
    """One estimator per preset for the module: model preparation (42 backbone passes) is paid once."""
    return {name: WaldoEstimator(name, weights="random", seed=4) for name in ("waldo", "sam6d")}


@pytest.mark.parametrize("name", ["waldo", "sam6d"])
def test_end_to_end_with_random_weights(box_scene, estimators, name):
    est = estimators[name]
    assert isinstance(est, Estimator)
    result = est.estimate(box_scene.observation, box_scene.model)
    K = preset(name).pipeline.hypotheses
    assert isinstance(result, list) and len(result) == K
    scores = [e.score for e in result]
    assert scores == sorted(scores, reverse=True)
    for e in result:
        np.testing.assert_allclose(e.R_cam_obj @ e.R_cam_obj.T, np.eye(3), atol=1e-5)
        assert np.all(np.isfinite(e.t_cam_obj_mm))
    stages = set(result[0].timings_s)
    assert {"preparation", "backbone", "coarse", "hypotheses", "dense_step_1", "total"} <= stages


def test_same_seed_same_output_regardless_of_order(box_scene):
    est = WaldoEstimator(with_tiny_backbone(preset("waldo")), weights="random", seed=4)
    ra = est.estimate(box_scene.observation, box_scene.model)
    est.estimate(_with(box_scene.observation, im_id=9), box_scene.model)  # another instance between
    rb = est.estimate(box_scene.observation, box_scene.model)
    for x, y in zip(ra, rb, strict=True):
        np.testing.assert_array_equal(x.R_cam_obj, y.R_cam_obj)
        np.testing.assert_array_equal(x.t_cam_obj_mm, y.t_cam_obj_mm)


def test_the_estimate_does_not_depend_on_torch_threads_and_leaves_them_as_they_were(box_scene):
    # the backbone runs on one thread fewer beside the prior's thread; the poses must not notice
    est = WaldoEstimator(with_tiny_backbone(preset("waldo")), weights="random", seed=4)
    before = torch.get_num_threads()
    try:
        out = {}
        for n in (1, 2):
            torch.set_num_threads(n)
            out[n] = est.estimate(box_scene.observation, box_scene.model)
            assert torch.get_num_threads() == n
    finally:
        torch.set_num_threads(before)
    for x, y in zip(out[1], out[2], strict=True):
        np.testing.assert_array_equal(x.R_cam_obj, y.R_cam_obj)
        np.testing.assert_array_equal(x.t_cam_obj_mm, y.t_cam_obj_mm)


@pytest.mark.parametrize("name", ["waldo", "waldo-nonet"])
def test_the_priors_overlapped_icp_changes_no_estimate(box_scene, name):
    out = {}
    for overlap in (True, False):
        est = WaldoEstimator(with_tiny_backbone(preset(name)), weights="random", seed=4, overlap=overlap)
        out[overlap] = est.estimate(box_scene.observation, box_scene.model)
    assert isinstance(out[True], list) and len(out[True]) == len(out[False])
    for x, y in zip(out[True], out[False], strict=True):
        np.testing.assert_array_equal(x.R_cam_obj, y.R_cam_obj)
        np.testing.assert_array_equal(x.t_cam_obj_mm, y.t_cam_obj_mm)
        assert x.score == y.score


def test_tiny_empty_and_depthless_masks(box_scene, estimators):
    est = estimators["sam6d"]
    obs = box_scene.observation
    rows, cols = np.nonzero(obs.mask)
    tiny = np.zeros_like(obs.mask)
    tiny[rows[:20], cols[:20]] = True  # 20 pixels: SAM-6D drops anything under 32
    result = est.estimate(_with(obs, mask=tiny), box_scene.model)
    assert isinstance(result, list) and np.isfinite(result[0].t_cam_obj_mm).all()
    empty = est.estimate(_with(obs, mask=np.zeros_like(obs.mask)), box_scene.model)
    assert isinstance(empty, NoEstimate) and "empty" in empty.reason
    nodepth = est.estimate(_with(obs, depth_m=np.zeros_like(obs.depth_m)), box_scene.model)
    assert isinstance(nodepth, NoEstimate) and "depth" in nodepth.reason


def test_depth_in_millimetres_is_rejected_with_the_fix(box_scene, estimators):
    est = estimators["sam6d"]
    obs = box_scene.observation
    with pytest.raises(ObservationError, match="millimetres"):
        est.estimate(_with(obs, depth_m=obs.depth_m * 1000.0), box_scene.model)
    with pytest.raises(ObservationError, match="bool"):
        est.estimate(_with(obs, mask=obs.mask.astype(np.uint8)), box_scene.model)


def test_missing_default_weights_say_how_to_get_them(monkeypatch, tmp_path):
    import waldo.pipeline

    monkeypatch.setattr(waldo.pipeline, "default_weights_path", lambda name: tmp_path / f"{name}.pt")
    with pytest.raises(WeightsError, match="waldo-bench train"):
        WaldoEstimator("waldo")


def test_last_diagnostics_expose_points_background_probabilities_and_hypotheses(box_scene, estimators):
    est = estimators["waldo"]
    est.estimate(box_scene.observation, box_scene.model)
    diag = est.last_diagnostics
    assert diag.obs_points_cam_mm.shape[1] == 3 and len(diag.obs_points_cam_mm) > 0
    assert diag.obs_prob_bg.shape == (len(diag.obs_points_cam_mm),)
    assert ((diag.obs_prob_bg >= 0) & (diag.obs_prob_bg <= 1)).all()
    assert 1 <= len(diag.hypotheses) <= est.config.pipeline.hypotheses
    # the points are the observed surface: their depth matches the observation's metric depth
    assert abs(np.median(diag.obs_points_cam_mm[:, 2]) - 1000 * np.median(
        box_scene.observation.depth_m[box_scene.observation.mask])) < 20
    est.estimate(_with(box_scene.observation, mask=np.zeros_like(box_scene.observation.mask)), box_scene.model)
    assert est.last_diagnostics is None  # never stale after a NoEstimate


def test_fit_ranking_orders_estimates_by_eq3_on_the_refined_poses(box_scene):
    from scipy.spatial import cKDTree

    cfg = with_tiny_backbone(preset("waldo").replace(**{"pipeline.pose_ranking": "fit", "pipeline.hypotheses": 4, "pipeline.fit_score": "eq3"}))
    est = WaldoEstimator(cfg, weights="random", seed=5)
    result = est.estimate(box_scene.observation, box_scene.model)
    scores = [e.score for e in result]
    assert scores == sorted(scores, reverse=True)
    # the score is Eq. 3 (observed points / summed distance to the posed model cloud, radius units)
    cloud = next(iter(est._models.values())).cloud
    obs_mm = est.last_diagnostics.obs_points_cam_mm
    for e in result:
        posed = cloud.points * cloud.radius_mm @ e.R_cam_obj.T + e.t_cam_obj_mm
        d, _ = cKDTree(posed).query(obs_mm)
        assert e.score == pytest.approx(1.0 / np.mean(d / cloud.radius_mm), rel=1e-3)


_BOX_SYMS = [np.diag(d) for d in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))]


def test_the_prior_hypothesis_joins_the_hypotheses_and_the_guard_keeps_it(box_scene):
    # random weights match nothing; the prior's ICP pose joins their hypotheses as one more and,
    # kept unrefined by the guard, wins the fit ranking
    changes = {"pipeline.hypotheses": 2, "pipeline.refine_guard": False}
    cfg = with_tiny_backbone(preset("waldo").replace(**changes))
    plain = WaldoEstimator(cfg, weights="random", seed=1).estimate(box_scene.observation, box_scene.model)
    unguarded = cfg.replace(**{"pipeline.prior_hypothesis": True})
    assert len(WaldoEstimator(unguarded, weights="random", seed=1).estimate(box_scene.observation, box_scene.model)) == 3
    guarded = unguarded.replace(**{"pipeline.refine_guard": True})
    result = WaldoEstimator(guarded, weights="random", seed=1).estimate(box_scene.observation, box_scene.model)
    assert len(plain) == 2 and len(result) == 3  # K + the prior's
    best = result[0]
    assert best.score >= plain[0].score
    assert min(rotation_angle_deg(best.R_cam_obj, box_scene.R_gt @ S) for S in _BOX_SYMS) < 10.0
    assert np.linalg.norm(best.t_cam_obj_mm - box_scene.t_gt_mm) < 0.1 * box_scene.model.diameter_mm


def test_the_refinement_guard_never_fits_worse(box_scene):
    cfg = with_tiny_backbone(preset("waldo").replace(**{"pipeline.hypotheses": 4}))
    guarded = WaldoEstimator(cfg, weights="random", seed=2).estimate(box_scene.observation, box_scene.model)
    est = WaldoEstimator(cfg.replace(**{"pipeline.refine_guard": False}), weights="random", seed=2)
    unguarded = est.estimate(box_scene.observation, box_scene.model)
    assert len(guarded) == len(unguarded) == 4
    # the same hypotheses: each keeps the better of its coarse and refined pose
    assert all(g >= u - 1e-6 for g, u in zip(sorted(e.score for e in guarded), sorted(e.score for e in unguarded), strict=True))
    coarse = est.last_diagnostics.hypotheses  # the coarse poses the guard may keep
    kept = [e for e in guarded if any(np.allclose(e.R_cam_obj, R, atol=1e-5) for R, _ in coarse)]
    refined = [e for e in guarded if any(np.allclose(e.R_cam_obj, u.R_cam_obj, atol=1e-6) for u in unguarded)]
    assert len(kept) + len(refined) >= 4


def test_prior_hypothesis_and_refine_guard_are_validated():
    with pytest.raises(WaldoError, match="refine_guard"):
        preset("waldo").replace(**{"pipeline.pose_ranking": "confidence"})
    with pytest.raises(WaldoError, match="prior_hypothesis"):
        preset("waldo").replace(**{"pipeline.prior_hypothesis": True, "matcher.registration_prior": False, "matcher.prior_kernel": False})


def _fit(points_mm, R, t_mm, obs_mm, radius_mm):
    d, _ = cKDTree(points_mm @ R.T + t_mm).query(obs_mm)
    return 1.0 / np.mean(d / radius_mm)


def test_the_prior_free_pass_pools_hypotheses_that_fit_at_least_as_well(box_scene):
    cfg = with_tiny_backbone(preset("waldo").replace(**{"pipeline.hypotheses": 2, "pipeline.prior_free_pass": False, "pipeline.fit_score": "eq3"}))
    est = WaldoEstimator(cfg, weights="random", seed=3)
    est.estimate(box_scene.observation, box_scene.model)
    plain = est.last_diagnostics.hypotheses
    pooled_est = WaldoEstimator(cfg.replace(**{"pipeline.prior_free_pass": True}), weights="random", seed=3)
    result = pooled_est.estimate(box_scene.observation, box_scene.model)
    pooled = pooled_est.last_diagnostics.hypotheses
    assert len(result) == len(pooled) == 2 and "coarse_prior_free" in result[0].timings_s
    assert "coarse_prior_free" not in est.estimate(box_scene.observation, box_scene.model)[0].timings_s
    cloud = next(iter(est._models.values())).cloud
    pts_mm, obs_mm = cloud.points * cloud.radius_mm, est.last_diagnostics.obs_points_cam_mm
    fits_plain = [_fit(pts_mm, R, t, obs_mm, cloud.radius_mm) for R, t in plain]
    fits_pooled = [_fit(pts_mm, R, t, obs_mm, cloud.radius_mm) for R, t in pooled]
    # the pool holds the prior-guided pass's hypotheses, so its best K fit at least as well, best first
    assert fits_pooled == sorted(fits_pooled, reverse=True)
    assert all(p >= q - 1e-6 for p, q in zip(fits_pooled, sorted(fits_plain, reverse=True), strict=True))
    # and the same seed gives the same estimate
    again = WaldoEstimator(cfg.replace(**{"pipeline.prior_free_pass": True}), weights="random", seed=3)
    assert np.allclose(again.estimate(box_scene.observation, box_scene.model)[0].R_cam_obj, result[0].R_cam_obj)


def test_the_prior_free_pass_does_nothing_for_a_network_without_a_prior(box_scene):
    changes = {"pipeline.hypotheses": 2, "matcher.registration_prior": False, "matcher.prior_kernel": False}
    cfg = with_tiny_backbone(preset("waldo").replace(**changes))
    with_pass = WaldoEstimator(cfg, weights="random", seed=3).estimate(box_scene.observation, box_scene.model)
    plain = WaldoEstimator(cfg.replace(**{"pipeline.prior_free_pass": False}), weights="random", seed=3)
    without = plain.estimate(box_scene.observation, box_scene.model)
    assert "coarse_prior_free" not in with_pass[0].timings_s
    assert all(np.allclose(a.R_cam_obj, b.R_cam_obj) for a, b in zip(with_pass, without, strict=True))


def test_the_depth_fit_score_is_eq3_times_the_squared_depth_consistency(box_scene):
    from waldo.verification import consistency_tolerance_mm, depth_consistency

    cfg = with_tiny_backbone(preset("waldo").replace(**{"pipeline.hypotheses": 3, "pipeline.fit_score": "eq3_depth"}))
    est = WaldoEstimator(cfg, weights="random", seed=4)
    result = est.estimate(box_scene.observation, box_scene.model)
    cloud = next(iter(est._models.values())).cloud
    pts_mm, obs_mm = cloud.points * cloud.radius_mm, est.last_diagnostics.obs_points_cam_mm
    obs = box_scene.observation
    tol = consistency_tolerance_mm(box_scene.model.diameter_mm)
    for e in result:
        c = depth_consistency(e.R_cam_obj[None], e.t_cam_obj_mm[None], pts_mm, cloud.normals, obs.depth_m, obs.K, obs.mask, tol)[0]
        assert e.score == pytest.approx(_fit(pts_mm, e.R_cam_obj, e.t_cam_obj_mm, obs_mm, cloud.radius_mm) * c**2, rel=2e-3, abs=1e-6)
    assert [e.score for e in result] == sorted((e.score for e in result), reverse=True)


def test_the_prior_free_pass_is_skipped_when_the_first_pass_agrees_with_the_depth_map(box_scene):
    cfg = with_tiny_backbone(preset("waldo").replace(**{"pipeline.hypotheses": 2, "pipeline.prior_free_skip_above": 1.0}))
    always = WaldoEstimator(cfg, weights="random", seed=6).estimate(box_scene.observation, box_scene.model)
    assert "coarse_prior_free" in always[0].timings_s  # 1.0: never skipped
    # 0.0: skipped as soon as any of the best pose's seeable surface agrees, as if there were no second pass
    skipping = WaldoEstimator(cfg.replace(**{"pipeline.prior_free_skip_above": 0.0}), weights="random", seed=6)
    skipped = skipping.estimate(box_scene.observation, box_scene.model)
    single = WaldoEstimator(cfg.replace(**{"pipeline.prior_free_pass": False}), weights="random", seed=6)
    without = single.estimate(box_scene.observation, box_scene.model)
    assert "coarse_prior_free" not in skipped[0].timings_s
    assert [e.score for e in skipped] == pytest.approx([e.score for e in without])
    assert all(np.allclose(a.R_cam_obj, b.R_cam_obj) for a, b in zip(skipped, without, strict=True))
    with pytest.raises(WaldoError, match="prior_free_skip_above"):
        preset("waldo").replace(**{"pipeline.prior_free_skip_above": 1.5})


def test_dynamic_sampling_reads_the_tokens_of_the_pass_that_drew_the_best_hypothesis(box_scene):
    """With ``visibility_pass="best"`` the occlusion tokens come from the prior-free pass when its
    hypothesis fits best; with "first" always from the prior-guided pass."""
    from waldo.geometry import random_rotation
    from waldo.matching import visibility_from_coarse

    R_wrong = random_rotation(np.random.default_rng(11)) @ box_scene.R_gt
    wrong = true_correspondence_oracle(R_wrong, box_scene.t_gt_mm + np.array([0.0, 0.0, 40.0]))
    right = true_correspondence_oracle(box_scene.R_gt, box_scene.t_gt_mm)

    def run(visibility_pass):
        coarse_calls = []

        def override(q):  # the prior-guided pass sees a wrong pose, the prior-free pass the true one
            if q.stage != "coarse":
                return right(q)
            logits = (wrong if not coarse_calls else right)(q)
            coarse_calls.append((q, logits))
            return logits

        cfg = with_tiny_backbone(preset("waldo").replace(**{
            "pipeline.hypotheses": 2, "pipeline.prior_free_skip_above": 1.0, "pipeline.visibility_pass": visibility_pass,
        }))
        est = WaldoEstimator(cfg, weights="random", seed=2, assignment_override=override)
        est.estimate(box_scene.observation, box_scene.model)
        assert len(coarse_calls) == 2  # both passes ran
        diag = est.last_diagnostics
        q = coarse_calls[0][0]
        obs_all = (diag.obs_points_cam_mm - q.centroid_mm) / q.radius_mm
        model_all = next(iter(est._models.values())).cloud.points
        expected = [
            1.0 - visibility_from_coarse(logits[0], q_.obs_points[0].numpy(), q_.model_points[0].numpy(), obs_all, model_all)[0]
            for q_, logits in coarse_calls
        ]
        return diag.obs_prob_bg, expected

    first, (from_first, from_second) = run("first")
    assert not np.allclose(from_first, from_second, atol=1e-3)  # the two passes disagree on what is seen
    assert np.allclose(first, from_first, atol=1e-6)
    best, (_, from_second) = run("best")
    assert np.allclose(best, from_second, atol=1e-6)
    with pytest.raises(WaldoError, match="visibility_pass"):
        preset("waldo").replace(**{"pipeline.visibility_pass": "last"})


def test_pooled_hypotheses_sets_how_many_of_the_two_passes_go_on(box_scene):
    cfg = with_tiny_backbone(preset("waldo").replace(**{"pipeline.hypotheses": 2, "pipeline.prior_free_skip_above": 1.0}))
    both = WaldoEstimator(cfg.replace(**{"pipeline.pooled_hypotheses": 4}), weights="random", seed=3)
    result = both.estimate(box_scene.observation, box_scene.model)
    assert "coarse_prior_free" in result[0].timings_s and len(result) == len(both.last_diagnostics.hypotheses) == 4
    default = WaldoEstimator(cfg, weights="random", seed=3).estimate(box_scene.observation, box_scene.model)
    assert len(default) == 2
    assert result[0].score >= default[0].score - 1e-6  # the two best of the pool are among the four
    with pytest.raises(WaldoError, match="pooled_hypotheses"):
        preset("waldo").replace(**{"pipeline.pooled_hypotheses": 7})  # K = 3: at most 6


def _forbid_network(net: torch.nn.Module) -> None:
    """Every module of ``net`` raises when called: what runs it fails the test."""

    def refuse(module, _inputs):
        raise AssertionError(f"the network ran ({type(module).__name__})")

    for module in net.modules():
        module.register_forward_pre_hook(refuse)


def _poses(result):
    return [(e.R_cam_obj, e.t_cam_obj_mm, e.score) for e in result]


def test_waldo_nonet_ranks_the_priors_runs_without_calling_the_network(box_scene):
    cfg = with_tiny_backbone(preset("waldo-nonet"))
    assert cfg.pipeline.stages == "prior_only" and cfg.pipeline.prior_runs == preset("waldo").pipeline.prior_runs
    runs = []
    for _ in range(2):  # two estimators: the same poses, the same scores
        est = WaldoEstimator(cfg, weights="random", seed=5)
        _forbid_network(est.net)
        result = est.estimate(box_scene.observation, box_scene.model)
        assert isinstance(result, list) and len(result) == cfg.pipeline.prior_runs
        runs.append(_poses(result))
    for (Ra, ta, sa), (Rb, tb, sb) in zip(*runs, strict=True):
        np.testing.assert_array_equal(Ra, Rb)
        np.testing.assert_array_equal(ta, tb)
        assert sa == sb
    scores = [s for _, _, s in runs[0]]
    assert scores == sorted(scores, reverse=True) and scores[0] > 0
    assert {"prior", "hypotheses", "total"} <= set(result[0].timings_s) and "backbone" not in result[0].timings_s
    # the registration on the box finds the pose (up to its symmetries) and the fit score picks it
    best = result[0]
    assert min(rotation_angle_deg(best.R_cam_obj, box_scene.R_gt @ S) for S in _BOX_SYMS) < 10.0
    assert np.linalg.norm(best.t_cam_obj_mm - box_scene.t_gt_mm) < 0.1 * box_scene.model.diameter_mm


def test_the_priors_early_stop_reaches_the_registration(box_scene):
    # prior_only returns one estimate per run made: with the stop at 0, the first run that
    # registers ends them; the pose is the full run list's first
    cfg = with_tiny_backbone(preset("waldo-nonet"))
    full = WaldoEstimator(cfg, weights="random", seed=5).estimate(box_scene.observation, box_scene.model)
    stop = WaldoEstimator(cfg.replace(**{"pipeline.prior_stop_above": 0.0}), weights="random", seed=5)
    one = stop.estimate(box_scene.observation, box_scene.model)
    assert isinstance(full, list) and isinstance(one, list) and len(full) == cfg.pipeline.prior_runs > len(one) == 1
    assert any(np.array_equal(one[0].R_cam_obj, e.R_cam_obj) for e in full)


def test_waldo_nonets_runs_hold_the_prior_waldo_computes(box_scene):
    # waldo with the prior's pose as one more hypothesis shows its prior; waldo-nonet's runs, from
    # the same draws and RANSAC seeds, include that pose (the best of them by ICP score)
    with_prior = with_tiny_backbone(preset("waldo").replace(**{"pipeline.prior_hypothesis": True}))
    waldo = WaldoEstimator(with_prior, weights="random", seed=6)
    waldo.estimate(box_scene.observation, box_scene.model)
    R_prior, t_prior = waldo.last_diagnostics.hypotheses[-1]
    nonet = WaldoEstimator(with_tiny_backbone(preset("waldo-nonet")), weights="random", seed=6)
    result = nonet.estimate(box_scene.observation, box_scene.model)
    assert any(np.allclose(e.R_cam_obj, R_prior, atol=1e-6) and np.allclose(e.t_cam_obj_mm, t_prior, atol=1e-4) for e in result)
    other_seed = WaldoEstimator(with_tiny_backbone(preset("waldo-nonet")), weights="random", seed=7)
    assert _poses(other_seed.estimate(box_scene.observation, box_scene.model))[0][2] != _poses(result)[0][2]


def test_waldo_nonet_gives_no_estimate_when_nothing_registers(box_scene):
    est = WaldoEstimator(with_tiny_backbone(preset("waldo-nonet")), weights="random")
    mask = np.zeros_like(box_scene.observation.mask)
    rows, cols = np.nonzero(box_scene.observation.mask)
    mask[rows[:12], cols[:12]] = True  # a sliver: too few voxels for FPFH-RANSAC
    result = est.estimate(_with(box_scene.observation, mask=mask), box_scene.model)
    assert isinstance(result, NoEstimate)


def test_waldo_noprior_runs_the_network_without_ever_registering(box_scene, monkeypatch):
    import waldo.matching

    def refuse(*_args, **_kwargs):
        raise AssertionError("the registration prior ran")

    monkeypatch.setattr(waldo.matching, "registration_runs", refuse)
    cfg = with_tiny_backbone(preset("waldo-noprior"))
    assert cfg.pipeline.stages == "network_only" and cfg.pipeline.hypotheses == preset("waldo").pipeline.hypotheses
    outs = [WaldoEstimator(cfg, weights="random", seed=3).estimate(box_scene.observation, box_scene.model) for _ in range(2)]
    for result in outs:
        assert isinstance(result, list) and len(result) == cfg.pipeline.hypotheses
        assert "prior" not in result[0].timings_s and "coarse_prior_free" not in result[0].timings_s
        assert {"backbone", "coarse", "dense_step_1"} <= set(result[0].timings_s)
    for x, y in zip(*outs, strict=True):
        np.testing.assert_array_equal(x.R_cam_obj, y.R_cam_obj)
        np.testing.assert_array_equal(x.t_cam_obj_mm, y.t_cam_obj_mm)
    # the prior withheld is the prior failed: waldo whose registration finds nothing estimates the same
    monkeypatch.setattr(waldo.matching, "registration_runs", lambda *_a, **_k: [])
    failed = WaldoEstimator(with_tiny_backbone(preset("waldo")), weights="random", seed=3)
    for x, y in zip(outs[0], failed.estimate(box_scene.observation, box_scene.model), strict=True):
        np.testing.assert_array_equal(x.R_cam_obj, y.R_cam_obj)


def test_stages_are_validated():
    with pytest.raises(WaldoError, match="stages"):
        preset("waldo").replace(**{"pipeline.stages": "prior"})
    with pytest.raises(WaldoError, match="reads no prior"):
        preset("waldo-nonet").replace(**{"matcher.registration_prior": False, "matcher.prior_kernel": False})
    assert preset("waldo").pipeline.stages == "all" and preset("sam6d").pipeline.stages == "all"


def test_dense_keep_within_refines_only_the_best_fitting_hypotheses(box_scene, monkeypatch):
    import waldo.pipeline as pipeline

    batches = []
    original = pipeline.dense_logits_under_poses

    def counting(net, obs, model, R, t, *args):
        batches.append(len(R))
        return original(net, obs, model, R, t, *args)

    monkeypatch.setattr(pipeline, "dense_logits_under_poses", counting)
    cfg = with_tiny_backbone(preset("waldo")).replace(**{"pipeline.dense_keep_within": 0.0})
    full = WaldoEstimator(cfg, weights="random", seed=4).estimate(box_scene.observation, box_scene.model)
    assert batches == [cfg.pipeline.hypotheses]  # 0 refines all K
    batches.clear()
    est = WaldoEstimator(cfg.replace(**{"pipeline.dense_keep_within": 1.0}), weights="random", seed=4)
    result = est.estimate(box_scene.observation, box_scene.model)
    # only the best-fitting hypothesis is refined; all K are still ranked, the others at their coarse pose
    assert batches == [1] and isinstance(full, list) and len(result) == len(full) == cfg.pipeline.hypotheses
    coarse = est.last_diagnostics.hypotheses
    unrefined = [e for e in result if any(np.allclose(e.R_cam_obj, R, atol=1e-6) and np.allclose(e.t_cam_obj_mm, t, atol=1e-3) for R, t in coarse)]
    assert len(unrefined) >= cfg.pipeline.hypotheses - 1
    assert [e.score for e in result] == sorted((e.score for e in result), reverse=True)
    with pytest.raises(WaldoError, match="dense_keep_within"):
        preset("waldo").replace(**{"pipeline.dense_keep_within": 1.5})
    # the confidence ranking refines all K (an unrefined hypothesis has no dense confidence)
    batches.clear()
    confidence = cfg.replace(**{"pipeline.dense_keep_within": 1.0, "pipeline.pose_ranking": "confidence", "pipeline.refine_guard": False})
    assert len(WaldoEstimator(confidence, weights="random", seed=4).estimate(box_scene.observation, box_scene.model)) == len(full)
    assert batches == [cfg.pipeline.hypotheses]
    assert preset("waldo").pipeline.dense_keep_within == 0.9 and preset("sam6d").pipeline.dense_keep_within == 0.0


def test_consistency_tokens_make_the_depth_check_read_the_occlusion_tokens(box_scene, monkeypatch):
    """With ``consistency_tokens`` the fits after the dense sampling read the network's P(visible)
    of the model points (weighted) in the depth check; at 0 (both presets) it is never passed."""
    import waldo.verification as verification

    seen = []
    original = verification.depth_consistency

    def recording(*args, **kwargs):
        seen.append(args[8] if len(args) > 8 else kwargs.get("behind_weights"))
        return original(*args, **kwargs)

    monkeypatch.setattr(verification, "depth_consistency", recording)
    cfg = with_tiny_backbone(preset("waldo"))
    WaldoEstimator(cfg, weights="random", seed=4).estimate(box_scene.observation, box_scene.model)
    assert seen and all(w is None for w in seen)
    seen.clear()
    est = WaldoEstimator(cfg.replace(**{"pipeline.consistency_tokens": 0.5}), weights="random", seed=4)
    assert isinstance(est.estimate(box_scene.observation, box_scene.model), list)
    weighted = [w for w in seen if w is not None]
    assert weighted and all(0.0 <= w.min() and w.max() <= 0.5 for w in weighted)
    with pytest.raises(WaldoError, match="consistency_tokens"):
        preset("waldo").replace(**{"pipeline.consistency_tokens": 2.0})
    assert preset("waldo").pipeline.consistency_tokens == 0.0 and preset("sam6d").pipeline.consistency_tokens == 0.0


def test_fit_token_weights_weigh_the_observed_points_of_every_later_fit(box_scene, monkeypatch):
    """With ``fit_token_weights`` every fit after the first coarse pass weighs the observed points
    by (1 - w) + w x P(foreground) of that pass; at 0 (both presets) every point counts alike."""
    import waldo.verification as verification

    seen = []
    original = verification.PoseFit.__call__

    def recording(self, *args, **kwargs):
        seen.append(None if self.obs_weights is None else np.array(self.obs_weights))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(verification.PoseFit, "__call__", recording)
    cfg = with_tiny_backbone(preset("waldo"))
    WaldoEstimator(cfg, weights="random", seed=4).estimate(box_scene.observation, box_scene.model)
    assert seen and all(w is None for w in seen)
    seen.clear()
    est = WaldoEstimator(cfg.replace(**{"pipeline.fit_token_weights": 0.5}), weights="random", seed=4)
    assert isinstance(est.estimate(box_scene.observation, box_scene.model), list)
    assert seen and all(w is not None for w in seen)
    assert all(w.shape == seen[0].shape and 0.5 <= w.min() and w.max() <= 1.0 for w in seen)
    with pytest.raises(WaldoError, match="fit_token_weights"):
        preset("waldo").replace(**{"pipeline.fit_token_weights": -0.1})
    assert preset("waldo").pipeline.fit_token_weights == 0.0 and preset("sam6d").pipeline.fit_token_weights == 0.0
