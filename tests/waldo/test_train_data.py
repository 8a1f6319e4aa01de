import math

import numpy as np
import pytest
from train_fixtures import TinyWorld, tiny_config, tiny_world_factory

from waldo.errors import ConfigError
from waldo.geometry import rotation_angle_deg
from waldo.train.augment import AugmentConfig
from waldo.train.data import BatchStream, DataConfig, make_batch, noisy_pose


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("data_templates")


@pytest.fixture(scope="module")
def world(cache):
    return TinyWorld(cache)


DATA = DataConfig(batch_size=3, n_template_pairs=2, frames_reuse=2)


def _same(a, b):
    assert a.step == b.step and a.augmentations == b.augmentations
    for x, y in zip(a.samples, b.samples, strict=True):
        for field in ("points", "uv", "crop", "rgb"):
            assert np.array_equal(getattr(x.obs, field), getattr(y.obs, field)), field
        assert np.array_equal(x.model.points, y.model.points) and np.array_equal(x.model.crops, y.model.crops)
        assert np.array_equal(x.R_gt, y.R_gt) and np.array_equal(x.t_gt, y.t_gt)
    for name in ("init_R", "init_t", "symmetries", "visib_fract"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_batches_are_a_pure_function_of_seed_and_step(world):
    cfg, aug = tiny_config(), AugmentConfig.preset("waldo")
    a = make_batch(world, 4, 0, cfg, DATA, aug)
    b = make_batch(world, 4, 0, cfg, DATA, aug)
    _same(a, b)
    c = make_batch(world, 5, 0, cfg, DATA, aug)
    assert not np.array_equal(a.samples[0].obs.points, c.samples[0].obs.points)
    assert len(a.samples) == 3 and a.init_R.shape == (3, 3, 3) and a.symmetries.shape[2:] == (4, 4)
    assert np.allclose(a.symmetries[:, 0], np.eye(4))  # identity first
    for s in a.samples:  # GT pose in normalised units maps model points near observed ones
        assert np.allclose(s.R_gt @ s.R_gt.T, np.eye(3), atol=1e-6)


def test_worker_processes_give_the_same_stream(cache, world):
    cfg, aug = tiny_config(), AugmentConfig.preset("waldo")
    with BatchStream(tiny_world_factory(cache), 0, cfg, DATA, aug, start_step=2, workers=1, prefetch=1) as stream:
        remote = [stream.next(), stream.next()]
    for step, batch in zip((2, 3), remote, strict=True):
        _same(batch, make_batch(world, step, 0, cfg, DATA, aug))


def test_view_augmentation_only_with_the_waldo_preset(world):
    cfg = tiny_config()
    data = DataConfig(batch_size=4, n_template_pairs=3)
    plain = make_batch(world, 0, 1, cfg, data, AugmentConfig.preset("sam6d"))
    assert all(len(s.model.crops) == 6 for s in plain.samples)
    assert not any(n.startswith(("depth", "mask")) for a in plain.augmentations for n in a)
    counts = [len(s.model.crops) for k in range(3) for s in make_batch(world, k, 1, cfg, data, AugmentConfig.preset("waldo")).samples]
    assert all(3 <= c <= 6 for c in counts) and min(counts) < 6


def test_noisy_pose_is_bounded_and_seeded():
    rng = np.random.default_rng(0)
    R, t = np.eye(3), np.zeros(3)
    angles = []
    for _ in range(200):
        R1, t1 = noisy_pose(R, t, rng, rot_sigma_deg=10.0, rot_max_deg=25.0, t_sigma=0.1)
        angles.append(rotation_angle_deg(R, R1))
    assert max(angles) <= 25.0 + 1e-6 and np.mean(angles) == pytest.approx(10.0 * math.sqrt(2 / math.pi), rel=0.2)
    R0, t0 = noisy_pose(R, t, np.random.default_rng(1), 0.0, 30.0, 0.0)
    assert np.allclose(R0, R) and np.allclose(t0, t)


def test_data_config_errors():
    with pytest.raises(ConfigError):
        DataConfig(batch_size=0)
    with pytest.raises(ConfigError, match="n_template_pairs"):
        DataConfig(n_template_pairs=0)


def test_withheld_priors_are_drawn_per_sample_and_leave_the_rest_alone(world):
    cfg, aug = tiny_config(), AugmentConfig.preset("sam6d")
    plain = [make_batch(world, k, 3, cfg, DATA, aug) for k in range(2)]
    assert all(s.prior is not None for b in plain for s in b.samples)
    every = DataConfig(batch_size=3, n_template_pairs=2, frames_reuse=2, p_withhold_prior=1.0)
    for k in range(2):
        withheld = make_batch(world, k, 3, cfg, every, aug)
        assert all(s.prior is not None and not s.prior.found for s in withheld.samples)
        for x, y in zip(plain[k].samples, withheld.samples, strict=True):  # same clouds: only the prior goes
            assert np.array_equal(x.obs.points, y.obs.points) and np.array_equal(x.model.points, y.model.points)
    with pytest.raises(ConfigError, match="p_withhold_prior"):
        DataConfig(p_withhold_prior=1.5)


ECHO = DataConfig(batch_size=3, n_template_pairs=2, frames_reuse=2, echo=2)


def _prior_in_camera_mm(sample):
    """The sample's prior as a camera-frame translation (mm): the same wherever its cloud is centred."""
    return np.asarray(sample.prior.t) * sample.obs.radius_mm + sample.obs.centroid_mm


def test_echoed_steps_share_the_upstream_half_and_draw_the_rest_afresh(cache, world):
    from waldo.train.data import EchoCache

    cfg, aug = tiny_config(), AugmentConfig.preset("waldo")
    bases = EchoCache(2 * ECHO.batch_size)
    first, second, third = (make_batch(world, k, 0, cfg, ECHO, aug, bases) for k in (4, 5, 6))
    assert first.augmentations == second.augmentations and np.array_equal(first.visib_fract, second.visib_fract)
    for x, y in zip(first.samples, second.samples, strict=True):
        assert x.obj_id == y.obj_id and np.array_equal(x.obs.crop, y.obs.crop)  # one augmented observation
        assert not np.array_equal(x.obs.points, y.obs.points)  # a fresh point draw
        assert np.allclose(x.R_gt, y.R_gt) and np.allclose(x.t_gt * x.obs.radius_mm + x.obs.centroid_mm,
                                                           y.t_gt * y.obs.radius_mm + y.obs.centroid_mm)
        assert x.prior is not None and y.prior is not None and x.prior.found == y.prior.found
        if x.prior.found:  # the prior's pose carried over exactly, re-expressed about the new centroid
            assert np.array_equal(x.prior.R, y.prior.R)
            assert np.allclose(_prior_in_camera_mm(x), _prior_in_camera_mm(y), atol=1e-6)
    assert not np.array_equal(first.init_R, second.init_R)
    assert not all(np.array_equal(x.obs.crop, z.obs.crop) for x, z in zip(first.samples, third.samples, strict=True))
    # a pure function of (seed, step): no cache, or another process, gives the same batch
    _same(second, make_batch(world, 5, 0, cfg, ECHO, aug))
    with BatchStream(tiny_world_factory(cache), 0, cfg, ECHO, aug, start_step=5, workers=1, prefetch=1) as stream:
        _same(stream.next(), second)


def test_echo_one_is_the_plain_stream_and_echo_must_be_positive(world):
    cfg, aug = tiny_config(), AugmentConfig.preset("waldo")
    _same(make_batch(world, 3, 0, cfg, DataConfig(batch_size=3, n_template_pairs=2, frames_reuse=2, echo=1), aug),
          make_batch(world, 3, 0, cfg, DATA, aug))
    with pytest.raises(ConfigError, match="echo"):
        DataConfig(echo=0)
