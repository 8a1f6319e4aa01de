import math

import numpy as np
import pytest

from waldo.errors import ConfigError, ModelError
from waldo.train import augment as A
from waldo.types import ObjectModel, Observation, TemplateView


def _disc(h=64, w=80, r=14, c=(32, 40)):
    rr, cc = np.mgrid[:h, :w]
    return (rr - c[0]) ** 2 + (cc - c[1]) ** 2 <= r * r


def _frame(seed=0, h=64, w=80):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    mask = _disc(h, w)
    depth = np.full((h, w), 1.0, np.float32)
    depth[mask] = 0.6
    K = np.array([[70.0, 0, w / 2], [0, 70.0, h / 2], [0, 0, 1]])
    return rgb, depth, mask, K


def _obs(seed=0):
    rgb, depth, mask, K = _frame(seed)
    return Observation(rgb=rgb, depth_m=depth, K=K, mask=mask, obj_id=1)


def test_depth_pixel_dropout_only_zeroes_pixels():
    _, depth, _, _ = _frame()
    out = A.depth_pixel_dropout(depth, np.random.default_rng(1), max_frac=0.5)
    changed = out != depth
    assert changed.any()
    assert np.all(out[changed] == 0)
    assert out.shape == depth.shape and out.dtype == depth.dtype


def test_depth_ellipse_dropout_zeroes_near_mask_only():
    _, depth, mask, _ = _frame()
    out = A.depth_ellipse_dropout(depth, mask, np.random.default_rng(2), max_count=3, max_radius_frac=0.3)
    changed = out != depth
    assert changed.any() and np.all(out[changed] == 0)
    # ellipses are centred on mask pixels: every hole touches the mask's bbox neighbourhood
    rows, cols = np.nonzero(changed)
    assert rows.min() >= 32 - 14 - 0.3 * 29 - 1 and cols.max() <= 40 + 14 + 0.3 * 29 + 1


def test_depth_noise_and_blur_keep_invalid_pixels():
    _, depth, _, _ = _frame()
    depth = depth.copy()
    depth[:5] = 0.0
    for out in (
        A.depth_noise(depth, np.random.default_rng(3), sigma_m=0.01),
        A.depth_blur(depth, np.random.default_rng(3), max_sigma_px=2.0),
    ):
        assert np.all(out[:5] == 0)
        assert np.all(out[5:] > 0)
    noisy = A.depth_noise(depth, np.random.default_rng(3), sigma_m=0.01)
    assert np.abs(noisy[5:] - depth[5:]).max() > 0
    blurred = A.depth_blur(depth, np.random.default_rng(3), max_sigma_px=2.0)
    assert np.allclose(blurred[5:20, 0:10], 1.0)  # flat valid regions are unchanged


def test_photometric_changes_rgb_only_and_keeps_dtype():
    rgb, _, _, _ = _frame()
    rng = np.random.default_rng(0)
    for out in (A.color_jitter(rgb, rng, 0.3, 0.3, 0.3, 10.0), A.rgb_noise(rgb, rng, 8.0), A.rgb_blur(rgb, rng, 1.5)):
        assert out.shape == rgb.shape and out.dtype == np.uint8 and not np.array_equal(out, rgb)


def test_virtual_camera_warp_keeps_points_consistent_with_pose():
    """Back-projecting the warped depth with K' must give the rotated original points."""
    rgb, depth, mask, K = _frame()
    R = np.eye(3)
    t = np.array([0.0, 0.0, 600.0])
    R_aug = A._rotation_xyz(math.radians(3), math.radians(-2), math.radians(25))
    rgb_w, depth_w, mask_w, K_w, R_w, t_w = A.virtual_camera_warp(rgb, depth, mask, K, R, t, R_aug, 1.1)
    assert np.allclose(R_w, R_aug) and np.allclose(t_w, R_aug @ t)
    assert K_w[0, 0] == pytest.approx(77.0) and K_w[0, 2] == K[0, 2]
    # The disc is a plane at z=0.6 in the old camera: transformed into the new camera, each warped
    # mask pixel's 3D point must lie on the rotated plane n . p = 0.6 with n = R_aug e_z.
    rows, cols = np.nonzero(mask_w & (depth_w > 0))
    z = depth_w[rows, cols]
    p = np.stack([(cols + 0.5 - K_w[0, 2]) * z / K_w[0, 0], (rows + 0.5 - K_w[1, 2]) * z / K_w[1, 1], z], 1)
    n = R_aug @ np.array([0.0, 0.0, 1.0])
    assert np.allclose(p @ n, 0.6, atol=1e-4)
    assert abs(int(mask_w.sum()) - int(mask.sum() * 1.21)) < 0.1 * mask.sum()


def test_augment_observation_deterministic_and_probabilities_respected():
    obs = _obs()
    R, t = np.eye(3), np.array([0.0, 0.0, 600.0])
    cfg = A.AugmentConfig.preset("waldo")
    a = A.augment_observation(obs, R, t, cfg, np.random.default_rng(5))
    b = A.augment_observation(obs, R, t, cfg, np.random.default_rng(5))
    for x, y in ((a.observation.rgb, b.observation.rgb), (a.observation.depth_m, b.observation.depth_m)):
        assert np.array_equal(x, y)
    assert np.array_equal(a.observation.mask, b.observation.mask) and a.applied == b.applied
    # all off: nothing changes
    off = A.augment_observation(obs, R, t, A.AugmentConfig.preset("none"), np.random.default_rng(5))
    assert off.applied == () and np.array_equal(off.observation.rgb, obs.rgb)
    assert np.array_equal(off.observation.depth_m, obs.depth_m) and np.array_equal(off.observation.mask, obs.mask)
    # empirical frequency follows the probability
    cfg = A.AugmentConfig(
        p_color_jitter=0.0, p_rgb_noise=0.0, p_rgb_blur=0.0, p_geometric=0.0, p_depth_pixel_dropout=0.3, p_mask_dilate=1.0
    )
    rng = np.random.default_rng(0)
    counts = {"depth_pixel_dropout": 0, "mask_dilate": 0}
    n = 300
    for _ in range(n):
        for name in A.augment_observation(obs, R, t, cfg, rng).applied:
            counts[name] += 1
    assert counts["mask_dilate"] == n
    assert abs(counts["depth_pixel_dropout"] / n - 0.3) < 0.08


def test_sam6d_preset_has_no_occlusion_augmentations():
    assert not A.AugmentConfig.preset("sam6d").occlusion_focused
    assert A.AugmentConfig.preset("waldo").occlusion_focused
    with pytest.raises(ConfigError, match="probability"):
        A.AugmentConfig(p_mask_bbox=1.5)
    with pytest.raises(ConfigError, match="preset"):
        A.AugmentConfig.preset("nope")


def _icosphere_dirs():
    import trimesh

    return trimesh.creation.icosphere(subdivisions=1).vertices  # 42 antipodal-symmetric directions


def test_opposing_pairs_on_icosphere_are_antipodal():
    d = _icosphere_dirs()
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    pairs = A.opposing_view_pairs(d)
    assert pairs.shape == (21, 2)
    assert sorted(pairs.ravel().tolist()) == list(range(42))
    assert np.allclose(np.einsum("ij,ij->i", d[pairs[:, 0]], d[pairs[:, 1]]), -1.0)


def _model_with_views():
    d = _icosphere_dirs()
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    templates = []
    for v in d:
        z = -v  # camera looks at the origin
        x = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        R_obj_cam = np.stack([x, np.cross(z, x), z], 1)
        R = R_obj_cam.T
        t = -R @ (v * 500.0)
        e = np.zeros((2, 2))
        templates.append(TemplateView(rgb=np.zeros((2, 2, 3), np.uint8), depth_m=e, mask=e > 0, K=np.eye(3), R_cam_obj=R, t_cam_obj_mm=t))
    n = 420
    return ObjectModel(
        obj_id=1, vertices_mm=np.zeros((0, 3)), faces=np.zeros((0, 3), np.int64), diameter_mm=100.0,
        points_mm=np.random.default_rng(0).normal(size=(n, 3)).astype(np.float32),
        normals=np.zeros((n, 3), np.float32), point_rgb=np.zeros((n, 3), np.uint8),
        point_view=np.repeat(np.arange(42), 10).astype(np.int16), templates=tuple(templates),
    )


def test_template_view_dirs_recover_camera_directions():
    model = _model_with_views()
    d = _icosphere_dirs()
    assert np.allclose(A.template_view_dirs(model), d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-9)


def test_view_augmentation_keeps_one_or_both_views_of_each_pair():
    model = _model_with_views()
    out = A.augment_model_views(model, np.random.default_rng(0), p_single=0.5)
    pairs = A.opposing_view_pairs(A.template_view_dirs(model))
    kept_views = set(np.unique(out.point_view).tolist())
    singles = 0
    for a, b in pairs:
        assert a in kept_views or b in kept_views  # never both dropped
        singles += (a in kept_views) != (b in kept_views)
    assert 0 < singles < 21
    assert len(out.points_mm) == 10 * len(kept_views)
    assert np.array_equal(A.augment_model_views(model, np.random.default_rng(0), 0.5).points_mm, out.points_mm)
    full = A.augment_model_views(model, np.random.default_rng(0), 0.0)
    assert len(full.points_mm) == len(model.points_mm)
    every = A.view_keep_mask(model.point_view, pairs, np.random.default_rng(1), 1.0)
    assert every.sum() == 210


def test_view_augmentation_needs_templates():
    model = _model_with_views()
    bare = ObjectModel(**{**model.__dict__, "templates": ()})
    with pytest.raises(ModelError, match="templates"):
        A.augment_model_views(bare, np.random.default_rng(0), 0.5)


def test_select_views_keeps_one_or_both_of_each_drawn_pair():
    pairs = np.arange(42).reshape(21, 2)
    rng = np.random.default_rng(0)
    views = A.select_views(pairs, rng, p_single=0.5, n_pairs=6)
    drawn = [p for p in pairs if p[0] in views or p[1] in views]
    assert len(drawn) == 6
    singles = sum((a in views) != (b in views) for a, b in drawn)
    assert 0 <= singles <= 6 and len(views) == 12 - singles
    assert len(A.select_views(pairs, rng, p_single=0.0)) == 42
    assert len(A.select_views(pairs, rng, p_single=1.0)) == 21
    a = A.select_views(pairs, np.random.default_rng(3), 0.5, 4)
    b = A.select_views(pairs, np.random.default_rng(3), 0.5, 4)
    assert np.array_equal(a, b)
    # over many draws, a pair keeps a single view about half the time
    rng = np.random.default_rng(1)
    counts = [len(A.select_views(pairs, rng, 0.5)) for _ in range(50)]
    assert abs(np.mean(counts) - 31.5) < 1.5
    with pytest.raises(ConfigError):
        A.select_views(pairs, rng, 0.5, n_pairs=0)
