"""Learning diagnostics and the gradient path: validation sets, ``evaluate``, and a network that
must overfit one fixed batch (a broken gradient path can never pass unnoticed)."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from train_fixtures import tiny_config, tiny_world_factory

from waldo.config import preset
from waldo.model.factory import build_network
from waldo.prior import NO_PRIOR, RegistrationPrior
from waldo.train.augment import AugmentConfig
from waldo.train.curves import read_validation
from waldo.train.data import DataConfig, make_batch
from waldo.train.loop import TrainConfig, train, train_step
from waldo.train.validation import (
    METRICS,
    _occlusion_metrics,
    build_validation_set,
    diagnostics_config,
    evaluate,
    no_information_loss,
    sample_settings,
)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return tiny_world_factory(tmp_path_factory.mktemp("val_templates"))()


def test_no_information_level_matches_the_token_plateau_figure():
    # waldo/train/README.md: 3.33 nats per direction at 196 points, 20.0 for three coarse blocks
    assert 3 * no_information_loss(196, 196) == pytest.approx(20.0, abs=0.05)


def test_validation_set_is_fixed_and_evaluate_reports_every_block(world):
    cfg = tiny_config()
    data = DataConfig(batch_size=2, n_template_pairs=2)
    a = build_validation_set(world, "seen", 5, 42, cfg, data)
    b = build_validation_set(world, "seen", 5, 42, cfg, data)
    assert len(a) == 5
    np.testing.assert_array_equal(a.samples[3].obs.points, b.samples[3].obs.points)
    # the sets do not depend on how a run echoes its training samples
    echoed = build_validation_set(world, "seen", 5, 42, cfg, dataclasses.replace(data, echo=4))
    for x, y in zip(a.samples, echoed.samples, strict=True):
        np.testing.assert_array_equal(x.obs.points, y.obs.points)
    net = build_network(cfg, seed=0)
    m1 = evaluate(net, a, cfg, TrainConfig().loss)
    m2 = evaluate(net, a, cfg, TrainConfig().loss)
    assert m1 == pytest.approx(m2, nan_ok=True)  # deterministic
    for stage in ("coarse", "dense"):
        for metric in ("corr_acc", "bal_acc", "occ_bal_acc", "occ_auc", "vis_frac", "loss_frac"):
            assert f"{stage}_{metric}" in m1 and f"{stage}_{metric}_se" in m1
            assert f"{stage}_b1_{metric}" in m1
    assert 0.0 <= m1["coarse_corr_acc"] <= 1.0 and 0.0 <= m1["coarse_bal_acc"] <= 1.0
    # an untrained network spreads its mass evenly: above the base-rate level
    assert m1["coarse_loss_frac"] > 1.0
    assert net.training  # evaluate restores the mode


def _column_logits(p_occ_logit: np.ndarray) -> torch.Tensor:
    """(1, 1+No, 1+Nm) logits whose column j puts ``p_occ_logit[j]`` on the token row, 0 elsewhere."""
    n_obs, n_model = 6, len(p_occ_logit)
    logits = torch.zeros(1, 1 + n_obs, 1 + n_model)
    logits[0, 0, 1:] = torch.as_tensor(p_occ_logit, dtype=torch.float32)
    return logits


def test_occlusion_metrics_score_the_token_against_visibility():
    occluded = np.array([1, 1, 0, 0, 0, 1, 0, 0], dtype=bool)
    occ_mask = torch.as_tensor(occluded)[None]  # (B=1, Nm)
    # a token that is surer of every occluded point than of every visible one: perfect
    bal, auc = _occlusion_metrics(_column_logits(np.where(occluded, 5.0, -5.0)), occ_mask)
    assert bal.item() == pytest.approx(1.0) and auc.item() == pytest.approx(1.0)
    # the reverse ordering: every occluded point ranked below every visible one
    bal, auc = _occlusion_metrics(_column_logits(np.where(occluded, -5.0, 5.0)), occ_mask)
    assert auc.item() == pytest.approx(0.0) and bal.item() == pytest.approx(0.0)
    # one constant probability carries no information: AUC 0.5 (ties count half), whatever the base rate
    bal, auc = _occlusion_metrics(_column_logits(np.full(8, 3.0)), occ_mask)
    assert auc.item() == pytest.approx(0.5) and bal.item() == pytest.approx(0.5)
    # against a brute-force Mann-Whitney count on random scores
    rng = np.random.default_rng(0)
    scores = rng.normal(size=8).round(1)
    _, auc = _occlusion_metrics(_column_logits(scores), occ_mask)
    pos, neg = scores[occluded], scores[~occluded]
    pairs = [(1.0 if a > b else 0.5 if a == b else 0.0) for a in pos for b in neg]
    assert auc.item() == pytest.approx(np.mean(pairs), abs=1e-6)
    # every model point visible: nothing to separate
    bal, auc = _occlusion_metrics(_column_logits(scores), torch.zeros_like(occ_mask))
    assert math.isnan(bal.item()) and math.isnan(auc.item())


def test_network_overfits_one_fixed_batch(world):
    """The whole network, descriptors included, driven by the real loss: on one batch the coarse
    loss must fall far below its no-information level and the matches must become right."""
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the same arithmetic under pytest-xdist as alone
    cfg = tiny_config()
    tc = TrainConfig(lr=3e-3, warmup_steps=0, data=DataConfig(batch_size=2, n_template_pairs=2))
    batch = make_batch(world, 0, 5, cfg, tc.data, AugmentConfig.preset("none"))
    vset = build_validation_set(world, "one", 2, 5, cfg, tc.data, chunk=2)
    net = build_network(cfg, seed=0)
    opt = torch.optim.AdamW(net.parameters(), lr=tc.lr)
    before = evaluate(net, vset, cfg, tc.loss)
    first = train_step(net, opt, batch, cfg, tc, torch.device("cpu")).scalars()["loss_coarse"]
    scalars: dict[str, float] = {}
    try:
        for _ in range(100):
            scalars = train_step(net, opt, batch, cfg, tc, torch.device("cpu")).scalars()
        after = evaluate(net, vset, cfg, tc.loss)
    finally:
        torch.set_num_threads(threads)
    levels = 3 * no_information_loss(cfg.matcher.coarse_points, cfg.matcher.coarse_points)
    assert scalars["loss_coarse"] < 0.5 * first and scalars["loss_coarse"] < 0.6 * levels
    assert scalars["fg_match_acc_coarse"] > 0.5  # the memorised batch's matches are right
    # evaluated on other point subsets of the same frames (eval mode), the pose-conditioned dense
    # stage has learnt too (the coarse stage memorised its own points, which need not transfer)
    assert after["dense_loss_frac"] < before["dense_loss_frac"] - 0.5


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU"))])
def test_train_with_validation_on_a_device_writes_curves_and_record(world, tmp_path, device):
    """The --device path: every tensor of a step and of the diagnostics follows ``device``."""
    cfg = tiny_config()
    tc = TrainConfig(
        steps=2, seed=1, workers=0, checkpoint_every=1, validate_every=1, device=device,
        data=DataConfig(batch_size=2, n_template_pairs=2), augment=AugmentConfig.preset("none"),
    )
    factory = tiny_world_factory(tmp_path / "templates")

    def sets(waldo_cfg):
        w = factory()
        return [build_validation_set(w, name, 3, seed, waldo_cfg, tc.data) for name, seed in (("seen", 1), ("unseen", 2))]

    res = train(factory, tmp_path / "run", tc, cfg, progress=False, validation=sets)
    val = read_validation(tmp_path / "run" / "validation.csv")
    assert set(val) == {"seen", "unseen"}
    assert list(val["seen"]["step"]) == [0, 1, 2]
    import json

    record = json.loads(res.record_path.read_text())
    assert record["validation"]["unseen"]["step"] == 2
    # metrics version 4: the three correspondence figures beside each other
    for key in ("coarse_corr_acc_no_prior", "coarse_corr_acc_prior", "coarse_corr_acc_prior_only", "coarse_occ_auc_no_prior"):
        assert key in record["validation"]["seen"]
    assert math.isfinite(record["validation"]["seen"]["coarse_loss_frac"])
    assert (tmp_path / "run" / "curves.png").stat().st_size > 0


@pytest.fixture(scope="module")
def small_set(world):
    return build_validation_set(world, "seen", 4, 42, tiny_config(), DataConfig(batch_size=2, n_template_pairs=2))


def _with_priors(vset, prior_of):
    return dataclasses.replace(vset, samples=tuple(dataclasses.replace(s, prior=prior_of(s)) for s in vset.samples))


def _gt_prior(sample) -> RegistrationPrior:
    return RegistrationPrior(R=sample.R_gt, t=sample.t_gt, fitness=1.0, found=True)


def test_a_network_that_ignores_the_prior_scores_the_same_without_it(small_set):
    # the prior's embedding ends in a zero layer at initialisation; a zero kernel gain makes the
    # logits ignore the prior entirely, so both passes must see the same points and agree exactly
    cfg = tiny_config()
    net = build_network(cfg, seed=0)
    with torch.no_grad():
        net.prior_gain.zero_()
    m = evaluate(net, _with_priors(small_set, _gt_prior), cfg, TrainConfig().loss)
    for stage in ("coarse", "dense"):
        for metric in METRICS:
            for block in ("", "_b1"):
                key = f"{stage}{block}_{metric}"
                assert m[f"{key}_no_prior"] == pytest.approx(m[key], nan_ok=True), key
        assert m[f"{stage}_corr_acc_prior"] == m[f"{stage}_corr_acc"]


def test_a_ground_truth_prior_is_right_alone_and_is_withheld_from_the_network(small_set):
    cfg = tiny_config()
    net = build_network(cfg, seed=0)
    with torch.no_grad():
        net.prior_gain.fill_(20.0)  # the kernel dominates the untrained network's logits
    m = evaluate(net, _with_priors(small_set, _gt_prior), cfg, TrainConfig().loss)
    assert m["prior_found_frac"] == 1.0
    assert m["coarse_corr_acc_prior_only"] > 0.9 and m["dense_corr_acc_prior_only"] > 0.9
    assert m["coarse_corr_acc_prior"] > 0.9  # the network follows the prior's kernel
    # without the prior the untrained network is near chance: it must not have read the prior
    assert m["coarse_corr_acc_no_prior"] < m["coarse_corr_acc_prior"] - 0.4


def test_a_failed_prior_implies_no_correspondences(small_set):
    cfg = tiny_config()
    net = build_network(cfg, seed=0)
    m = evaluate(net, _with_priors(small_set, lambda s: NO_PRIOR), cfg, TrainConfig().loss)
    assert m["prior_found_frac"] == 0.0 and m["coarse_corr_acc_prior_only"] == 0.0
    # both passes read NO_PRIOR: the same inputs, the same figures
    assert m["coarse_corr_acc_no_prior"] == pytest.approx(m["coarse_corr_acc"])


def test_diagnostics_use_the_presets_prior_recipe_and_share_samples_across_presets(world):
    run = tiny_config().replace(**{"pipeline.prior_registration": "compact", "pipeline.prior_runs": 1})
    diag = diagnostics_config(run, "waldo")
    recipe = preset("waldo").pipeline
    assert (diag.pipeline.prior_registration, diag.pipeline.prior_runs) == (recipe.prior_registration, recipe.prior_runs)
    assert diag.replace(**{"pipeline.prior_registration": "compact", "pipeline.prior_runs": 1}) == run  # nothing else moved
    assert sample_settings(diag) != sample_settings(run)
    # the two presets differ in tokens and sampling, not in what a sample is made of
    waldo_cfg, sam6d_cfg = diagnostics_config(tiny_config("waldo"), "waldo"), diagnostics_config(tiny_config("sam6d"), "sam6d")
    assert sample_settings(waldo_cfg) == sample_settings(sam6d_cfg)
    data = DataConfig(batch_size=2, n_template_pairs=1)
    a = build_validation_set(world, "seen", 2, 7, waldo_cfg, data)
    b = build_validation_set(world, "seen", 2, 7, sam6d_cfg, data)
    for sa, sb in zip(a.samples, b.samples, strict=True):
        np.testing.assert_array_equal(sa.obs.points, sb.obs.points)
        np.testing.assert_array_equal(sa.model.points, sb.model.points)
        np.testing.assert_array_equal(sa.prior.R, sb.prior.R)
