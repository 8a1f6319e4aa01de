import dataclasses
import json

import numpy as np
import pytest
import torch
from train_fixtures import tiny_config, tiny_world_factory

from waldo.checkpoint import load_checkpoint
from waldo.errors import ConfigError
from waldo.train.augment import AugmentConfig
from waldo.train.curves import CURVE_COLUMNS, read_curves
from waldo.train.data import DataConfig
from waldo.train.loop import TrainConfig, train


@pytest.fixture(scope="module")
def world_factory(tmp_path_factory):
    return tiny_world_factory(tmp_path_factory.mktemp("tiny_templates"))


def _cfg(steps, **kw):
    return TrainConfig(
        preset="waldo", steps=steps, seed=3, workers=0, checkpoint_every=2, warmup_steps=2, lr=1e-3,
        data=DataConfig(batch_size=2, n_template_pairs=2), augment=AugmentConfig.preset("waldo"), **kw,
    )


def _state(path):
    return torch.load(path, map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def full_run(world_factory, tmp_path_factory):
    """An uninterrupted 3-step run, shared by the tests below (training is the slow part)."""
    out = tmp_path_factory.mktemp("full_run")
    return out, train(world_factory, out, _cfg(3), tiny_config(), progress=False)


def test_three_step_run_writes_checkpoint_curves_plot_record(world_factory, full_run):
    tmp_path, result = full_run
    for name in ("checkpoint.pt", "curves.csv", "curves.png", "run.json", "final.pt", "final.json"):
        assert (tmp_path / name).is_file(), name
    assert not list(tmp_path.glob("*.tmp*"))
    curves = read_curves(tmp_path / "curves.csv")
    assert list(curves) == list(CURVE_COLUMNS)
    assert curves["step"].tolist() == [0, 1, 2]
    assert np.all(np.isfinite(curves["loss"])) and np.all(curves["loss"] > 0)
    record = json.loads((tmp_path / "run.json").read_text())
    assert record["steps"] == 3 and record["seed"] == 3 and record["preset"] == "waldo"
    assert record["wall_s"] > 0 and "cpu_count" in record["machine"]
    assert set(record["final_losses_last20"]) >= {"loss", "loss_coarse", "loss_dense"}
    state = _state(tmp_path / "checkpoint.pt")
    assert state["step"] == 3 and len(state["curves"]) == 3
    # the shipped-format network loads with the estimator's loader (weights_only)
    net, cfg, meta = load_checkpoint(result.weights_path)
    assert meta["steps"] == 3 and cfg == tiny_config()
    # an existing run is not overwritten by accident
    with pytest.raises(ConfigError, match="--resume"):
        train(world_factory, tmp_path, _cfg(3), tiny_config(), progress=False)


def test_resume_reproduces_the_uninterrupted_run(world_factory, full_run, tmp_path):
    full = full_run[0]
    part = tmp_path / "part"
    train(world_factory, part, _cfg(2), tiny_config(), progress=False)  # "interrupted" after 2 steps
    assert _state(part / "checkpoint.pt")["step"] == 2
    train(world_factory, part, _cfg(3), tiny_config(), resume=True, progress=False)
    a, b = _state(full / "checkpoint.pt"), _state(part / "checkpoint.pt")
    assert b["step"] == 3
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    ca, cb = np.array(a["curves"]), np.array(b["curves"])
    loss_cols = [CURVE_COLUMNS.index(c) for c in CURVE_COLUMNS if not c.endswith("_s")]
    assert np.array_equal(ca[:, loss_cols], cb[:, loss_cols], equal_nan=True)
    assert read_curves(part / "curves.csv")["step"].tolist() == [0, 1, 2]
    # a changed estimator preset does not break a run: it continues with its own stored config
    changed = tiny_config().replace(**{"pipeline.radius_filter_scale": 1.4})
    train(world_factory, part, _cfg(4), changed, resume=True, progress=False)
    state = _state(part / "checkpoint.pt")
    assert state["step"] == 4
    assert state["waldo_config"]["pipeline"]["radius_filter_scale"] == tiny_config().pipeline.radius_filter_scale
    # resuming with different training settings is refused, naming what differs
    with pytest.raises(ConfigError, match="lr"):
        train(world_factory, part, dataclasses.replace(_cfg(4), lr=5e-4), tiny_config(), resume=True, progress=False)


def test_resume_with_other_settings_names_the_field(world_factory, full_run, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(full_run[0], out)
    other = dataclasses.replace(_cfg(4), data=DataConfig(batch_size=1, n_template_pairs=2))
    with pytest.raises(ConfigError, match=r"data\.batch_size: 2 -> 1"):
        train(world_factory, out, other, tiny_config(), resume=True, progress=False)


def test_bad_device_and_config_errors():
    with pytest.raises(ConfigError, match="device"):
        TrainConfig(device="tpu")
    with pytest.raises(ConfigError):
        TrainConfig(steps=-1)


def test_resume_accepts_other_execution_settings(world_factory, full_run, tmp_path):
    """Threads and workers change how a run executes, not what its steps compute."""
    part = tmp_path / "part"
    train(world_factory, part, _cfg(2), tiny_config(), progress=False)
    train(world_factory, part, dataclasses.replace(_cfg(3), torch_threads=1, checkpoint_every=5), tiny_config(), resume=True, progress=False)
    assert _state(part / "checkpoint.pt")["step"] == 3


def test_fork_continues_the_parent_under_other_augmentations(world_factory, full_run, tmp_path):
    parent = tmp_path / "parent"
    train(world_factory, parent, _cfg(2), tiny_config(), progress=False)
    fork = tmp_path / "fork"
    no_aug = dataclasses.replace(_cfg(3), augment=AugmentConfig.preset("sam6d"))
    train(world_factory, fork, no_aug, tiny_config(), progress=False, init_from=parent / "checkpoint.pt")
    state = _state(fork / "checkpoint.pt")
    assert state["step"] == 3 and len(state["curves"]) == 3
    # the fork's first two steps are the parent's, the third trained under its own settings
    assert np.array_equal(np.array(state["curves"])[:2, 2], np.array(_state(parent / "checkpoint.pt")["curves"])[:, 2])
    record = json.loads((fork / "run.json").read_text())
    assert record["forked_from"]["step"] == 2
    assert any(d.startswith("augment.p_depth_noise") for d in record["forked_from"]["differs"])
    assert state["train_config"]["augment"]["p_depth_noise"] == 0.0
    # it is an ordinary run from then on: resuming it with its own settings works
    train(world_factory, fork, dataclasses.replace(no_aug, steps=4), tiny_config(), resume=True, progress=False)
    assert json.loads((fork / "run.json").read_text())["forked_from"]["step"] == 2


def test_fork_refuses_another_network_a_missing_parent_and_a_step_count_not_above_it(world_factory, full_run, tmp_path):
    parent = full_run[0] / "checkpoint.pt"
    with pytest.raises(ConfigError, match="network differs"):
        other = tiny_config().replace(**{"matcher.token_layout": "shared"})
        train(world_factory, tmp_path / "a", _cfg(4), other, progress=False, init_from=parent)
    with pytest.raises(ConfigError, match="no such"):
        train(world_factory, tmp_path / "b", _cfg(4), tiny_config(), progress=False, init_from=tmp_path / "missing.pt")
    with pytest.raises(ConfigError, match="above"):
        train(world_factory, tmp_path / "c", _cfg(3), tiny_config(), progress=False, init_from=parent)


def test_fork_from_network_only_weights_continues_the_step_count(world_factory, full_run, tmp_path):
    weights = full_run[1].weights_path  # final.pt: waldo.checkpoint format, 3 steps, no optimiser state
    fork = tmp_path / "warm"
    train(world_factory, fork, _cfg(5), tiny_config(), progress=False, init_from=weights)
    state = _state(fork / "checkpoint.pt")
    assert state["step"] == 5 and state["optimizer"] is not None
    # the parent's curves (its curves.csv beside final.pt) come along: the history is whole
    curves = read_curves(fork / "curves.csv")
    assert curves["step"].tolist() == [0, 1, 2, 3, 4]
    assert np.array_equal(curves["loss"][:3], read_curves(full_run[0] / "curves.csv")["loss"])
    record = json.loads((fork / "run.json").read_text())
    assert record["forked_from"]["step"] == 3 and record["forked_from"]["optimizer_state"] is False
    assert record["steps"] == 5


def test_fork_from_shipped_weights_takes_their_curves_file_and_ignores_a_foreign_one(world_factory, full_run, tmp_path):
    """Shipped weights keep their curves as ``<name>_curves.csv`` (``waldo/weights/waldo_curves.csv``):
    a fork shows that history; a curves file of other columns is ignored, not misread."""
    import shutil

    shipped = tmp_path / "shipped"
    shipped.mkdir()
    shutil.copy(full_run[1].weights_path, shipped / "mynet.pt")
    shutil.copy(full_run[0] / "curves.csv", shipped / "mynet_curves.csv")
    train(world_factory, tmp_path / "a", _cfg(4), tiny_config(), progress=False, init_from=shipped / "mynet.pt")
    assert read_curves(tmp_path / "a" / "curves.csv")["step"].tolist() == [0, 1, 2, 3]
    (shipped / "mynet_curves.csv").write_text("step,something_else\n0,1.0\n")
    train(world_factory, tmp_path / "b", _cfg(4), tiny_config(), progress=False, init_from=shipped / "mynet.pt")
    assert read_curves(tmp_path / "b" / "curves.csv")["step"].tolist() == [3]


def test_fork_grafts_the_registration_prior_onto_weights_without_one(world_factory, tmp_path):
    """Weights trained without the prior fork into a run that reads one: every parent parameter is
    kept, the prior's embedding is new and listed in the record, the step count continues."""
    from waldo.checkpoint import save_checkpoint
    from waldo.model.factory import build_network

    old = tiny_config().replace(**{"matcher.registration_prior": False, "matcher.prior_kernel": False})
    parent_net = build_network(old, seed=9)
    parent = save_checkpoint(tmp_path / "old.pt", parent_net, old, {"steps": 2})
    fork = tmp_path / "grafted"
    train(world_factory, fork, _cfg(3), tiny_config(), progress=False, init_from=parent)
    record = json.loads((fork / "run.json").read_text())
    assert record["forked_from"]["step"] == 2 and record["steps"] == 3
    grafted = record["forked_from"]["grafted"]
    assert {k.split(".")[0] for k in grafted} == {"prior_embed", "prior_gain", "prior_log_sigma"}
    net, cfg, _ = load_checkpoint(fork / "final.pt")
    assert cfg.matcher.registration_prior and cfg.matcher.prior_kernel and net.prior_embed is not None


def test_fork_grafts_the_prior_kernel_onto_weights_with_the_prior_embedding_only(world_factory, tmp_path):
    """The kernel graft: a network that reads the prior but has no kernel keeps every
    parameter (its prior embedding included); only the kernel's gain and width are new."""
    from waldo.checkpoint import save_checkpoint
    from waldo.model.factory import build_network

    old = tiny_config().replace(**{"matcher.prior_kernel": False})
    parent_net = build_network(old, seed=9)
    parent = save_checkpoint(tmp_path / "old.pt", parent_net, old, {"steps": 2})
    fork = tmp_path / "kernel"
    train(world_factory, fork, _cfg(3, stages="coarse", freeze_backbone=True), tiny_config(), progress=False, init_from=parent)
    assert sorted(json.loads((fork / "run.json").read_text())["forked_from"]["grafted"]) == ["prior_gain", "prior_log_sigma"]
    net, cfg, _ = load_checkpoint(fork / "final.pt")
    assert cfg.matcher.prior_kernel
    # the kernel's gain learnt in the coarse phase; the parent's own parameters came along
    assert not torch.allclose(net.prior_gain, torch.full_like(net.prior_gain, 0.5))
    a = parent_net.state_dict()
    assert torch.equal(net.state_dict()["dense.in_norm.weight"], a["dense.in_norm.weight"])


def test_coarse_phase_with_a_frozen_backbone_changes_only_the_coarse_path(world_factory, full_run, tmp_path):
    """``freeze_backbone`` + ``stages="coarse"``: the backbone and the dense stage keep the parent's
    weights exactly, the coarse path learns, and the curves carry no dense loss."""
    parent = full_run[1].weights_path
    fork = tmp_path / "coarse_phase"
    train(world_factory, fork, _cfg(5, freeze_backbone=True, stages="coarse", prior_lr_mult=10.0), tiny_config(),
          progress=False, init_from=parent)
    before, _, _ = load_checkpoint(parent)
    after, _, _ = load_checkpoint(fork / "final.pt")
    a, b = before.state_dict(), after.state_dict()
    frozen = [k for k in a if k.startswith(("backbone.", "point_embed.", "dense_in.", "dense_geo.", "position.", "dense."))]
    assert frozen and all(torch.equal(a[k], b[k]) for k in frozen)
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("coarse."))
    curves = read_curves(fork / "curves.csv")  # the parent's rows (steps 0-2) come first
    assert np.isnan(curves["loss_dense"][curves["step"] >= 3]).all() and np.isfinite(curves["loss_dense"][:3]).all()
    with pytest.raises(ConfigError, match="stages"):
        TrainConfig(stages="fine")


def test_dense_phase_changes_only_the_dense_stage(world_factory, full_run, tmp_path):
    """``stages="dense"``: the backbone, point embedding, prior and coarse path keep the parent's
    weights exactly, the dense stage learns, and the curves carry no coarse loss."""
    parent = full_run[1].weights_path
    fork = tmp_path / "dense_phase"
    train(world_factory, fork, _cfg(5, freeze_backbone=True, stages="dense"), tiny_config(), progress=False, init_from=parent)
    before, _, _ = load_checkpoint(parent)
    after, _, _ = load_checkpoint(fork / "final.pt")
    a, b = before.state_dict(), after.state_dict()
    dense = ("dense_in.", "dense_geo.", "position.", "dense.")
    frozen = [k for k in a if not k.startswith(dense)]
    assert any(k.startswith("coarse.") for k in frozen) and all(torch.equal(a[k], b[k]) for k in frozen)
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("dense."))
    curves = read_curves(fork / "curves.csv")
    assert np.isnan(curves["loss_coarse"][curves["step"] >= 3]).all() and np.isfinite(curves["loss_dense"]).all()


def test_an_echoed_frozen_backbone_run_resumes_exactly(world_factory, tmp_path):
    """Echoed samples (with the observed crops' feature maps reused under a frozen backbone) are
    still a pure function of (seed, step): an interrupted run resumes to the same network."""
    def cfg(steps):
        return dataclasses.replace(_cfg(steps, freeze_backbone=True), data=DataConfig(batch_size=2, n_template_pairs=2, echo=2))

    full, part = tmp_path / "full", tmp_path / "part"
    train(world_factory, full, cfg(3), tiny_config(), progress=False)
    train(world_factory, part, cfg(1), tiny_config(), progress=False)  # stops inside an echo chunk
    train(world_factory, part, cfg(3), tiny_config(), resume=True, progress=False)
    a, b = _state(full / "checkpoint.pt"), _state(part / "checkpoint.pt")
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert json.loads((full / "run.json").read_text())["train_config"]["data"]["echo"] == 2


def test_a_run_from_before_a_new_setting_resumes_at_its_default(world_factory, full_run, tmp_path):
    import shutil

    out = tmp_path / "old"
    shutil.copytree(full_run[0], out)
    state = _state(out / "checkpoint.pt")
    del state["train_config"]["data"]["echo"]  # a checkpoint written before data echoing existed
    torch.save(state, out / "checkpoint.pt")
    train(world_factory, out, _cfg(4), tiny_config(), resume=True, progress=False)
    assert _state(out / "checkpoint.pt")["step"] == 4
    with pytest.raises(ConfigError, match=r"data\.echo: 1 -> 2"):
        echoed = dataclasses.replace(_cfg(5), data=DataConfig(batch_size=2, n_template_pairs=2, echo=2))
        train(world_factory, out, echoed, tiny_config(), resume=True, progress=False)
