"""The dense stage's weighted SVD on assignments with known correspondences."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from waldo.hypotheses import Hypotheses, best_fitting, eq3_scores, pose_from_assignment


def _problem(token_rows: int, n: int = 64, seed: int = 0):
    """Observed points = R model + t; logits favour the true pair, and for the first
    ``token_rows`` rows the token even more (an arg-max on the token, mass still informative)."""
    rng = np.random.default_rng(seed)
    pts_m = torch.as_tensor(rng.normal(size=(n, 3)), dtype=torch.float32)
    R = torch.as_tensor(Rotation.random(random_state=seed).as_matrix(), dtype=torch.float32)
    t = torch.tensor([0.1, -0.2, 0.3])
    pts_o = pts_m @ R.T + t
    logits = torch.full((1, n + 1, n + 1), -5.0)
    logits[0, 1:, 1:] += 12.0 * torch.eye(n)
    logits[0, 1 : 1 + token_rows, 0] = 12.0  # these rows' dual-softmax arg-max is the token
    return logits, pts_o[None], pts_m[None], R, t


@pytest.mark.parametrize("svd_weights", ["foreground", "soft"])
def test_exact_correspondences_give_the_exact_pose(svd_weights):
    logits, pts_o, pts_m, R, t = _problem(token_rows=0)
    out = pose_from_assignment(logits, pts_o, pts_m, svd_weights=svd_weights)
    torch.testing.assert_close(out.R[0], R, atol=1e-3, rtol=0)
    torch.testing.assert_close(out.t[0], t, atol=1e-3, rtol=0)
    assert out.confidence[0] > 0.9


def test_fewer_than_three_foreground_points_fall_back_to_soft_weights():
    logits, pts_o, pts_m, R, t = _problem(token_rows=62)  # 2 foreground rows fix no rotation
    out = pose_from_assignment(logits, pts_o, pts_m, svd_weights="foreground")
    torch.testing.assert_close(out.R[0], R, atol=1e-2, rtol=0)
    assert out.fg_fraction[0] == pytest.approx(2 / 64)


def test_soft_weights_use_rows_whose_arg_max_is_the_token():
    logits, pts_o, pts_m, R, t = _problem(token_rows=64)
    out = pose_from_assignment(logits, pts_o, pts_m, svd_weights="soft")
    torch.testing.assert_close(out.R[0], R, atol=1e-2, rtol=0)
    assert out.confidence[0] == 0.0  # no foreground by arg-max: the confidence cannot rank it
    with pytest.raises(ValueError, match="svd_weights"):
        pose_from_assignment(logits, pts_o, pts_m, svd_weights="hard")


def test_argmax_correspondences_are_exact_where_a_spread_mass_pulls_the_mean_inside():
    """The visible half of a sphere, each row's mass shared between its true model point and that
    point's nearest neighbours: the weighted means lie inside the surface, so the solved
    translation is pulled off; the arg-max correspondences are exact."""
    n = 300
    i = np.arange(n) + 0.5
    phi, theta = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i  # a Fibonacci sphere
    sphere = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    pts_m = torch.as_tensor(sphere, dtype=torch.float32)
    visible = np.flatnonzero(sphere[:, 2] > 0.0)  # the half facing the camera
    R, t = torch.eye(3), torch.tensor([0.0, 0.0, 3.0])
    pts_o = pts_m[visible] @ R.T + t
    logits = torch.full((1, len(visible) + 1, n + 1), -5.0)
    near = np.argsort(((sphere[visible, None] - sphere[None]) ** 2).sum(-1), axis=1)[:, 1:7]
    for row, (j, nbrs) in enumerate(zip(visible, near, strict=True)):
        logits[0, 1 + row, 1 + j] = 12.0
        logits[0, 1 + row, 1 + nbrs] = 11.0
    mean = pose_from_assignment(logits, pts_o[None], pts_m[None], correspondence="mean")
    hard = pose_from_assignment(logits, pts_o[None], pts_m[None], correspondence="argmax")
    torch.testing.assert_close(hard.R[0], R, atol=1e-4, rtol=0)
    torch.testing.assert_close(hard.t[0], t, atol=1e-4, rtol=0)
    assert float(torch.linalg.norm(mean.t[0] - t)) > 0.01  # the means sit inside the sphere (0.02 of a unit radius)
    with pytest.raises(ValueError, match="correspondence"):
        pose_from_assignment(logits, pts_o[None], pts_m[None], correspondence="median")


def test_trimmed_resolves_drop_gross_mismatches():
    """A quarter of the rows matched to wrong, far model points: one solve is pulled off, the
    re-solves on the inliers of the last pose recover the true pose."""
    logits, pts_o, pts_m, R, t = _problem(token_rows=0, n=80)
    wrong = torch.arange(20)
    logits[0, 1 + wrong, 1:] = -5.0
    logits[0, 1 + wrong, 1 + (wrong + 40)] = 12.0  # rows 0-19 now match model points 40-59
    once = pose_from_assignment(logits, pts_o, pts_m, inlier_threshold=0.5)
    trimmed = pose_from_assignment(logits, pts_o, pts_m, inlier_threshold=0.5, trim_iters=3)
    err = lambda out: float(torch.linalg.norm(out.R[0] - R) + torch.linalg.norm(out.t[0] - t))  # noqa: E731
    assert err(trimmed) < 1e-3 < 0.1 < err(once)


def _hyps(rotvecs_deg, t):
    R = torch.as_tensor(Rotation.from_rotvec(np.asarray(rotvecs_deg, dtype=np.float64), degrees=True).as_matrix(), dtype=torch.float32)
    return Hypotheses(R=R, t=torch.as_tensor(np.asarray(t), dtype=torch.float32), scores=torch.arange(len(R), dtype=torch.float32))


def test_best_fitting_keeps_the_k_poses_that_fit_best_across_the_pooled_sets():
    rng = np.random.default_rng(0)
    model = torch.as_tensor(rng.uniform(-1, 1, (500, 3)) * [1.0, 0.6, 0.3], dtype=torch.float32)
    R_gt = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    t_gt = np.array([0.1, -0.2, 0.05])
    observed = torch.as_tensor(model.numpy()[:200] @ R_gt.T + t_gt, dtype=torch.float32)
    gt_rotvec = np.degrees(Rotation.from_matrix(R_gt).as_rotvec())
    # set a: poses off by 40 and 20 degrees; set b: the true pose and one off by 60
    off = lambda deg: gt_rotvec + np.array([deg, 0.0, 0.0])  # noqa: E731
    a = _hyps([off(40), off(20)], [t_gt, t_gt])
    b = _hyps([gt_rotvec, off(60)], [t_gt, t_gt])
    def fit(R, t):
        return eq3_scores(R, t, observed, model)

    pooled_fits = torch.cat([fit(a.R, a.t), fit(b.R, b.t)])
    best, fits = best_fitting([a, b], pooled_fits, 2)
    assert torch.allclose(fits, eq3_scores(best.R, best.t, observed, model))
    assert torch.allclose(best.R[0], b.R[0]) and torch.allclose(best.R[1], a.R[1])  # true, then 20 degrees off
    assert fits[0] > fits[1]
    assert best.scores.tolist() == [0.0, 1.0]  # each keeps its own set's score
    assert len(best_fitting([a, b], pooled_fits, 9)[0].R) == 4  # k beyond the pool keeps every pose
    with pytest.raises(ValueError, match="k >= 1"):
        best_fitting([a], pooled_fits[:2], 0)
    with pytest.raises(ValueError, match="one fit per pooled hypothesis"):
        best_fitting([a, b], pooled_fits[:3], 2)


def test_weighted_eq3_counts_each_point_by_its_weight():
    gen = torch.Generator().manual_seed(3)
    model = torch.rand(200, 3, generator=gen)
    observed = torch.cat([model[:50] + 0.01, torch.full((5, 3), 3.0)])  # 50 on the surface, 5 far off
    R, t = torch.eye(3)[None], torch.zeros(1, 3)
    plain = eq3_scores(R, t, observed, model)
    torch.testing.assert_close(eq3_scores(R, t, observed, model, weights_o=torch.full((55,), 0.3)), plain)
    # weight 0 on the far points: the fit of the on-surface points alone, far above the plain one
    on_only = torch.cat([torch.ones(50), torch.zeros(5)])
    torch.testing.assert_close(eq3_scores(R, t, observed, model, weights_o=on_only), eq3_scores(R, t, observed[:50], model))
    assert eq3_scores(R, t, observed, model, weights_o=on_only) > 5 * plain
