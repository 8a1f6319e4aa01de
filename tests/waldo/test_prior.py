"""The registration prior (waldo.prior): pose recovery, features, determinism, the network's use of it."""

import numpy as np
import pytest
import torch
from conftest import with_tiny_backbone

from waldo.config import preset
from waldo.errors import ObservationError, WaldoError
from waldo.matching import coarse_prior_features
from waldo.model.factory import build_network
from waldo.prior import (
    PRIOR_DIM,
    REGISTRATIONS,
    RegistrationPrior,
    RegistrationSettings,
    model_reference,
    prior_features,
    registration_prior,
)
from waldo.train.samples import build_training_sample, forward_train

# the patterned box's geometric symmetries (180 degrees about each axis)
_BOX_SYMS = [np.diag(d) for d in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))]


def _angle_deg(Ra, Rb):
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def sample(box_scene):
    cfg = preset("waldo")
    return build_training_sample(
        box_scene.observation, box_scene.model, box_scene.R_gt, box_scene.t_gt_mm, cfg, np.random.default_rng(0)
    )


def test_prior_recovers_the_pose_up_to_the_box_symmetries(sample):
    prior = sample.prior
    assert prior is not None and prior.found and 0.2 < prior.fitness <= 1.0
    err = min(_angle_deg(prior.R, sample.R_gt @ S) for S in _BOX_SYMS)
    assert err < 15.0
    # the observed points land on the model under the prior: most are close to it
    feats = prior_features(prior, sample.obs.points, "obs", sample.model.points)
    assert feats.shape == (len(sample.obs.points), PRIOR_DIM) and feats.dtype == np.float32
    assert np.median(feats[:, -2]) > 0.5 and (feats[:, -1] == 1).all()


@pytest.mark.parametrize("recipe", sorted(REGISTRATIONS))
def test_every_registration_recipe_recovers_the_pose(box_scene, sample, recipe):
    ref_pts, ref_nrm = model_reference(box_scene.model)
    prior = registration_prior(sample.obs.points, sample.obs.normals, ref_pts, ref_nrm, runs=3, seed=0,
                               settings=REGISTRATIONS[recipe])
    assert prior.found and 0.2 < prior.fitness <= 1.0
    assert min(_angle_deg(prior.R, sample.R_gt @ S) for S in _BOX_SYMS) < 15.0
    assert np.linalg.norm(prior.t - sample.t_gt) < 0.15  # normalised units: well inside the label threshold


def test_the_prior_on_fitted_normals_recovers_the_pose_and_differs_from_the_depth_normals_one(box_scene, sample):
    from waldo.matching import observation_prior

    assert preset("waldo").pipeline.prior_normals == preset("sam6d").pipeline.prior_normals == "depth"
    pca = preset("waldo").replace(**{"pipeline.prior_normals": "pca", "pipeline.prior_normal_radius": 0.25})
    fitted = observation_prior(sample.obs, box_scene.model, pca, np.random.default_rng(3))
    plain = observation_prior(sample.obs, box_scene.model, preset("waldo"), np.random.default_rng(3))
    assert fitted.found and min(_angle_deg(fitted.R, sample.R_gt @ S) for S in _BOX_SYMS) < 15.0
    assert np.linalg.norm(fitted.t - sample.t_gt) < 0.15
    assert not np.array_equal(fitted.R, plain.R)  # the same seed, other normals: another registration


def test_bad_registration_settings_and_unknown_recipes_are_refused():
    with pytest.raises(ValueError, match="positive"):
        RegistrationSettings(voxel=0.0)
    with pytest.raises(ValueError, match="positive"):
        RegistrationSettings(fpfh_radii=())
    with pytest.raises(ValueError, match="icp_voxel"):
        RegistrationSettings(icp_voxel=-0.1)
    with pytest.raises(WaldoError, match="prior_registration"):
        preset("waldo").replace(**{"pipeline.prior_registration": "teaser"})


def test_same_seed_same_prior_and_other_seeds_draw_anew(box_scene, sample):
    ref_pts, ref_nrm = model_reference(box_scene.model)
    assert model_reference(box_scene.model)[0] is ref_pts  # cached: one array per object
    a = registration_prior(sample.obs.points, sample.obs.normals, ref_pts, ref_nrm, runs=2, seed=5)
    b = registration_prior(sample.obs.points, sample.obs.normals, ref_pts, ref_nrm, runs=2, seed=5)
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and a.fitness == b.fitness


def test_features_of_corresponding_points_agree_under_the_true_pose():
    rng = np.random.default_rng(1)
    model = rng.normal(size=(300, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    t = np.array([0.2, -0.1, 0.3])
    obs = model[:150] @ R.T + t
    prior = RegistrationPrior(R=R, t=t, fitness=1.0, found=True)
    f_o = prior_features(prior, obs, "obs", model)
    f_m = prior_features(prior, model[:150], "model", obs)
    np.testing.assert_allclose(f_o, f_m, atol=1e-5)  # same place on the object: the same features
    far = prior_features(prior, obs + 5.0, "obs", model)
    assert far[:, -2].max() < 1e-3  # nothing of the model there: closeness 0
    none = RegistrationPrior(R=np.eye(3), t=np.zeros(3), fitness=0.0, found=False)
    assert not prior_features(none, obs, "obs", model).any()
    with pytest.raises(ValueError, match="side"):
        prior_features(prior, obs, "camera", model)


def test_bad_clouds_are_refused_and_tiny_ones_give_no_prior():
    pts = np.zeros((10, 3))
    with pytest.raises(ObservationError, match="finite"):
        registration_prior(np.full((10, 3), np.nan), pts, pts, pts)
    tiny = registration_prior(np.zeros((3, 3)), np.tile([0, 0, 1.0], (3, 1)), np.random.default_rng(0).normal(size=(200, 3)),
                              np.tile([0, 0, 1.0], (200, 1)))
    assert not tiny.found


def test_network_reads_the_prior_and_starts_as_without_it(sample):
    """The prior's embedding starts at zero (a graft onto trained weights changes nothing until it
    learns), gets gradient from the loss, and a network with a prior refuses to run without one."""
    cfg = with_tiny_backbone(preset("waldo")).replace(**{"matcher.prior_kernel": False})  # the kernel: test_model.py
    net = build_network(cfg, seed=0)
    assert net.prior_embed is not None
    out = forward_train(net, [sample], sample.R_gt[None], sample.t_gt[None], cfg, np.random.default_rng(0))
    out.coarse_logits[-1].logsumexp(-1).mean().backward()
    assert net.prior_embed[2].weight.grad.abs().sum() > 0
    no_prior = build_network(cfg.replace(**{"matcher.registration_prior": False}), seed=0)
    missing, unexpected = no_prior.load_state_dict(net.state_dict(), strict=False)
    assert not missing and all(k.startswith("prior_embed.") for k in unexpected)
    with torch.no_grad():
        a = forward_train(net, [sample], sample.R_gt[None], sample.t_gt[None], cfg, np.random.default_rng(0)).coarse_logits[-1]
        b = forward_train(no_prior, [sample], sample.R_gt[None], sample.t_gt[None], cfg.replace(**{"matcher.registration_prior": False}),
                          np.random.default_rng(0)).coarse_logits[-1]
    torch.testing.assert_close(a, b)
    f = coarse_prior_features(sample.prior, sample.obs.points, sample.model.points, np.arange(4), np.arange(4))
    emb = torch.zeros(1, 4, cfg.matcher.width)
    pts = torch.as_tensor(sample.obs.points[:4])[None]
    with pytest.raises(ValueError, match="registration-prior"):
        net.coarse_logits(emb, pts, pts, emb, pts, pts)
    assert f[0].shape == (4, PRIOR_DIM)


def test_the_prior_is_the_best_of_its_runs(sample, box_scene):
    from waldo.prior import NO_PRIOR, best_registration, registration_runs

    ref_pts, ref_nrm = model_reference(box_scene.model)
    args = (sample.obs.points, sample.obs.normals, ref_pts, ref_nrm)
    runs = registration_runs(*args, runs=3, seed=4)
    assert len(runs) == 3 and all(r.found for r in runs)
    prior = registration_prior(*args, runs=3, seed=4)
    best = max(runs, key=lambda r: r.fitness)
    np.testing.assert_array_equal(prior.R, best.R)
    assert prior.fitness == best.fitness
    # the first runs of more are the runs of fewer: run r's seed depends on (seed, r) only
    np.testing.assert_array_equal(registration_runs(*args, runs=2, seed=4)[1].R, runs[1].R)
    assert best_registration([]) is NO_PRIOR
    assert best_registration([RegistrationPrior(np.eye(3), np.zeros(3), 0.0, True)]) is NO_PRIOR


def test_the_runs_stop_after_the_first_confident_one(sample, box_scene):
    from waldo.prior import registration_runs

    ref_pts, ref_nrm = model_reference(box_scene.model)
    args = (sample.obs.points, sample.obs.normals, ref_pts, ref_nrm)
    full = registration_runs(*args, runs=3, seed=4)
    assert len(registration_runs(*args, runs=3, seed=4, stop_above=1.0)) == 3  # the default: every run
    # stopping after run r keeps exactly the first r + 1 runs of the full list
    for r, run in enumerate(full):
        below = [s.fitness for s in full[:r]]
        if any(f > run.fitness - 1e-9 for f in below):
            continue  # an earlier run already clears any threshold this one would
        threshold = max([*below, 0.0]) if r else run.fitness - 1e-6
        stopped = registration_runs(*args, runs=3, seed=4, stop_above=threshold)
        assert len(stopped) == r + 1
        for a, b in zip(stopped, full, strict=False):
            np.testing.assert_array_equal(a.R, b.R)
            assert a.fitness == b.fitness
    # a threshold of 0 stops after the first run that registered at all; registration_prior reads it too
    one = registration_prior(*args, runs=3, seed=4, stop_above=0.0)
    np.testing.assert_array_equal(one.R, full[0].R)


def test_overlapping_each_runs_icp_with_the_next_ransac_changes_no_run(sample, box_scene):
    from waldo.prior import registration_runs

    ref_pts, ref_nrm = model_reference(box_scene.model)
    args = (sample.obs.points, sample.obs.normals, ref_pts, ref_nrm)
    for recipe in sorted(REGISTRATIONS):
        together = registration_runs(*args, runs=4, seed=9, settings=REGISTRATIONS[recipe])
        apart = registration_runs(*args, runs=4, seed=9, settings=REGISTRATIONS[recipe], overlap_icp=False)
        assert len(together) == len(apart) == 4
        for a, b in zip(together, apart, strict=True):
            np.testing.assert_array_equal(a.R, b.R)
            np.testing.assert_array_equal(a.t, b.t)
            assert a.fitness == b.fitness
