"""Training samples and the training forward, on the inference stages of ``waldo.matching``.

    sample = build_training_sample(observation, object_model, R_gt, t_gt_mm, config, rng, views=...)
    out = forward_train(net, [sample, ...], init_R, init_t, config, rng)   # init = GT + noise
    y_o, y_m = nearest_neighbour_labels(obs_pts, model_pts, R_gt, t_gt)  # per block's point sets

``out.coarse_logits`` / ``out.dense_logits`` hold every block's (B, 1+No, 1+Nm) logits (Eq. 1 /
tau, token row and column at index 0); ``out.*_idx`` the sampled indices into the sample's
``obs.points`` / ``model.points`` (so labels come from ``sample.obs.points[idx]``;
``nearest_neighbour_labels`` is ``waldo.geometry``'s).
"""

from __future__ import annotations

import contextlib
import hashlib
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from waldo.config import WaldoConfig
from waldo.geometry import ball_query
from waldo.matching import (
    ModelCloud,
    ObservedCloud,
    as_tensor,
    coarse_prior_features,
    images_to_tensor,
    model_cloud,
    observation_prior,
    observed_cloud,
    prior_pose_tensors,
    select_dense,
    visibility_from_coarse,
)
from waldo.model.network import WaldoNet
from waldo.observation import process_observation
from waldo.prior import RegistrationPrior
from waldo.sampling import farthest_point_sampling
from waldo.types import ObjectModel, Observation

__all__ = ["TrainingSample", "TrainingOutputs", "TemplateFeatureCache", "build_training_sample", "forward_train"]


@dataclass(frozen=True)
class TrainingSample:
    """One training instance: clouds plus the ground-truth pose in normalised units
    (p_obs = R_gt p_model + t_gt), and the registration prior when the network reads one."""

    obs: ObservedCloud
    model: ModelCloud
    R_gt: np.ndarray
    t_gt: np.ndarray
    obj_id: int
    prior: RegistrationPrior | None = None


def build_training_sample(
    observation: Observation,
    model: ObjectModel,
    R_gt: np.ndarray,
    t_gt_mm: np.ndarray,
    config: WaldoConfig,
    rng: np.random.Generator,
    views: np.ndarray | None = None,
    prior_from: Callable[[ObservedCloud], RegistrationPrior | None] | None = None,
) -> TrainingSample | None:
    """Preprocess one (observation, object model, GT pose) exactly as inference does.

    ``views`` restricts the model cloud to some templates (view augmentation, and fewer backbone
    passes per step). ``prior_from``: the registration prior of the observed cloud from elsewhere
    (an echoed sample's base, ``waldo.train.data``) instead of registering it here. Returns None
    when the observation has nothing to estimate (empty mask / no valid depth).
    """
    processed = process_observation(
        observation, model.radius_mm, rng, config.backbone.image_size,
        radius_filter_scale=config.pipeline.radius_filter_scale,
    )
    if isinstance(processed, str):
        return None
    radii = config.matcher.descriptor_radii
    obs = observed_cloud(processed, config.pipeline.observed_points, rng, radii)
    mdl = model_cloud(model, config.pipeline.model_points, config.backbone.image_size, rng, views, radii)
    t_norm = (np.asarray(t_gt_mm, dtype=np.float64) - obs.centroid_mm) / obs.radius_mm
    prior = observation_prior(obs, model, config, rng) if prior_from is None else prior_from(obs)
    return TrainingSample(
        obs=obs, model=mdl, R_gt=np.asarray(R_gt, dtype=np.float64), t_gt=t_norm, obj_id=model.obj_id, prior=prior
    )


class TemplateFeatureCache:
    """Feature maps of template crops under a frozen backbone, keyed by the crop's bytes (a bounded
    LRU: ``capacity`` maps of C x h x w floats each, ~100 kB at 224 px)."""

    def __init__(self, capacity: int = 4096) -> None:
        self.capacity = capacity
        self._maps: OrderedDict[bytes, torch.Tensor] = OrderedDict()

    def get(self, key: bytes) -> torch.Tensor | None:
        hit = self._maps.get(key)
        if hit is not None:
            self._maps.move_to_end(key)
        return hit

    def put(self, key: bytes, fmap: torch.Tensor) -> None:
        self._maps[key] = fmap
        while len(self._maps) > self.capacity:
            self._maps.popitem(last=False)


def _cached_template_maps(
    net: WaldoNet, crops: np.ndarray, cache: TemplateFeatureCache, device: torch.device | str
) -> torch.Tensor:
    keys = [hashlib.blake2b(np.ascontiguousarray(c).tobytes(), digest_size=16).digest() for c in crops]
    maps: list[torch.Tensor | None] = [cache.get(k) for k in keys]
    todo = [i for i, fm in enumerate(maps) if fm is None]
    if todo:
        with torch.no_grad():
            new = net.encode_images(images_to_tensor(crops[todo], device))
        for j, i in enumerate(todo):
            maps[i] = new[j]
            cache.put(keys[i], new[j])
    return torch.stack([fm for fm in maps if fm is not None])


@dataclass(frozen=True)
class TrainingOutputs:
    """Every block's logits and the sampled indices of a training batch.

    coarse_logits / dense_logits: tuples of (B, 1+N, 1+N) tensors; *_coarse_idx (B, Nc) and
    *_dense_idx (B, Nd) int64 numpy indices into the samples' obs/model point arrays.
    """

    coarse_logits: tuple[torch.Tensor, ...]
    dense_logits: tuple[torch.Tensor, ...]
    obs_coarse_idx: np.ndarray
    model_coarse_idx: np.ndarray
    obs_dense_idx: np.ndarray
    model_dense_idx: np.ndarray


def forward_train(
    net: WaldoNet,
    samples: list[TrainingSample],
    init_R: np.ndarray,
    init_t: np.ndarray,
    config: WaldoConfig,
    rng: np.random.Generator,
    device: torch.device | str = "cpu",
    template_cache: TemplateFeatureCache | None = None,
    with_dense: bool = True,
    obs_cache: TemplateFeatureCache | None = None,
) -> TrainingOutputs:
    """Full forward of a batch with every block's logits; the dense stage runs from the given
    initial poses (B, 3, 3) / (B, 3) (normalised; GT plus noise in training). Dense sets are
    sampled as at inference (from the detached coarse probabilities).

    A frozen backbone (no parameter requires grad) runs without gradients, and with a
    ``template_cache`` each template crop goes through it once per run: a template's crop is the
    same in every sample of its object, so its feature map is too. ``with_dense=False`` stops
    after the coarse stage (``dense_logits`` empty, dense indices of width 0): a coarse-only phase.
    ``obs_cache``: the same for the observed crops, which repeat when samples are echoed
    (``DataConfig.echo``); kept apart so that crops seen once do not evict the templates."""
    m = config.matcher
    B = len(samples)
    frozen = not any(p.requires_grad for p in net.backbone.parameters())
    backbone_grad = torch.no_grad if frozen else contextlib.nullcontext
    obs_crops = np.stack([s.obs.crop for s in samples])
    if frozen and obs_cache is not None:
        obs_maps = _cached_template_maps(net, obs_crops, obs_cache, device)
    else:
        with backbone_grad():
            obs_maps = net.encode_images(images_to_tensor(obs_crops, device))
    model_crops: list[np.ndarray] = []
    offsets: list[int] = []
    for s in samples:
        offsets.append(sum(len(c) for c in model_crops))
        model_crops.append(s.model.crops)
    crops = np.concatenate(model_crops)
    if frozen and template_cache is not None:
        model_maps = _cached_template_maps(net, crops, template_cache, device)
    else:
        with backbone_grad():
            model_maps = net.encode_images(images_to_tensor(crops, device))
    No = len(samples[0].obs.points)
    emb_o = net.point_features(
        obs_maps, torch.arange(B, device=device)[:, None].expand(B, No),
        as_tensor(np.stack([s.obs.uv for s in samples]), device), as_tensor(np.stack([s.obs.rgb for s in samples]), device),
        as_tensor(np.stack([s.obs.descriptors for s in samples]), device),
    )
    emb_m = net.point_features(
        model_maps, as_tensor(np.stack([s.model.view + off for s, off in zip(samples, offsets, strict=True)]), device),
        as_tensor(np.stack([s.model.uv for s in samples]), device), as_tensor(np.stack([s.model.rgb for s in samples]), device),
        as_tensor(np.stack([s.model.descriptors for s in samples]), device),
    )
    ci_o = np.stack([farthest_point_sampling(s.obs.points, m.coarse_points, rng) for s in samples])
    ci_m = np.stack([farthest_point_sampling(s.model.points, m.coarse_points, rng) for s in samples])

    def gather(x: torch.Tensor, idx: np.ndarray) -> torch.Tensor:
        it = as_tensor(idx, device)
        return torch.gather(x, 1, it[..., None].expand(*it.shape, x.shape[-1]))

    P_o = as_tensor(np.stack([s.obs.points for s in samples]), device)
    N_o = as_tensor(np.stack([s.obs.normals for s in samples]), device)
    P_m = as_tensor(np.stack([s.model.points for s in samples]), device)
    N_m = as_tensor(np.stack([s.model.normals for s in samples]), device)
    prior_o = prior_m = None
    if m.registration_prior:
        feats = []
        for b, s in enumerate(samples):
            if s.prior is None:
                raise ValueError("this network reads a registration prior; build its samples with the same config")
            f = coarse_prior_features(s.prior, s.obs.points, s.model.points, ci_o[b], ci_m[b])
            assert f is not None  # a prior always gives features (a failed one, zeros)
            feats.append(f)
        prior_o = as_tensor(np.stack([f[0] for f in feats]), device)
        prior_m = as_tensor(np.stack([f[1] for f in feats]), device)
    coarse = net.coarse_logits(
        gather(emb_o, ci_o), gather(P_o, ci_o), gather(N_o, ci_o), gather(emb_m, ci_m), gather(P_m, ci_m), gather(N_m, ci_m),
        prior_o=prior_o, prior_m=prior_m,
        prior_pose=prior_pose_tensors([s.prior for s in samples], device) if m.prior_kernel else None,
    )
    if not with_dense:
        empty = np.zeros((B, 0), dtype=np.int64)
        return TrainingOutputs(
            coarse_logits=tuple(coarse), dense_logits=(), obs_coarse_idx=ci_o, model_coarse_idx=ci_m,
            obs_dense_idx=empty, model_dense_idx=empty,
        )
    di_o, di_m, sp_o, sp_m = [], [], [], []
    groups_o: list[list[np.ndarray]] = [[] for _ in m.sa_radii]
    groups_m: list[list[np.ndarray]] = [[] for _ in m.sa_radii]
    for b, s in enumerate(samples):
        vis_o, vis_m = visibility_from_coarse(
            coarse[-1][b], s.obs.points[ci_o[b]], s.model.points[ci_m[b]], s.obs.points, s.model.points, config.pipeline.interpolation_k
        )
        d_o = select_dense(s.obs.points, vis_o, m.dense_points, config, rng)
        d_m = select_dense(s.model.points, vis_m, m.dense_points, config, rng)
        di_o.append(d_o)
        di_m.append(d_m)
        sp_o.append(farthest_point_sampling(s.obs.points[d_o], m.sparse_points, rng))
        sp_m.append(farthest_point_sampling(s.model.points[d_m], m.sparse_points, rng))
        for g, (r, ns) in enumerate(zip(m.sa_radii, m.sa_samples, strict=True)):
            groups_o[g].append(ball_query(s.obs.points[d_o], r, ns))
            groups_m[g].append(ball_query(s.model.points[d_m], r, ns))
    di_o_a, di_m_a = np.stack(di_o), np.stack(di_m)
    sp_o_a, sp_m_a = np.stack(sp_o), np.stack(sp_m)
    R0 = as_tensor(np.asarray(init_R, dtype=np.float32), device)
    t0 = as_tensor(np.asarray(init_t, dtype=np.float32), device)
    pd_o, nd_o = gather(P_o, di_o_a), gather(N_o, di_o_a)
    pd_m, nd_m = gather(P_m, di_m_a), gather(N_m, di_m_a)
    geo_o = net.dense_geometry(gather(pd_o, sp_o_a), gather(nd_o, sp_o_a))
    geo_m = net.dense_geometry(gather(pd_m, sp_m_a), gather(nd_m, sp_m_a))
    dense = net.dense_logits(
        gather(emb_o, di_o_a), (pd_o - t0[:, None]) @ R0, nd_o @ R0, [as_tensor(np.stack(g), device) for g in groups_o],
        gather(emb_m, di_m_a), pd_m, nd_m, [as_tensor(np.stack(g), device) for g in groups_m],
        as_tensor(sp_o_a, device), as_tensor(sp_m_a, device), geo_o, geo_m, all_blocks=True,
    )
    return TrainingOutputs(
        coarse_logits=tuple(coarse), dense_logits=tuple(dense),
        obs_coarse_idx=ci_o, model_coarse_idx=ci_m, obs_dense_idx=di_o_a, model_dense_idx=di_m_a,
    )
