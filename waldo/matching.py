"""The network's stages wired together, shared by inference (``waldo.pipeline``) and training
(``waldo.train.samples``): point clouds in normalised units, per-point embeddings, coarse matching,
occlusion probabilities, dense sampling and dense matching.

Normalised units: observed points are centred on their centroid and divided by the object
radius; model points are divided by the radius. A pose (R, t) maps normalised model points to
normalised observed points; ``t_mm = radius_mm * t + centroid_mm``.

The training samples and the training forward (every block's logits from given initial poses)
are in ``waldo.train.samples``; they reuse these stages so training preprocesses exactly as
inference does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from waldo.config import WaldoConfig
from waldo.descriptors import fitted_normals, fpfh_descriptors, model_descriptors
from waldo.errors import ObservationError
from waldo.geometry import ball_query
from waldo.hypotheses import token_probabilities
from waldo.model.network import WaldoNet
from waldo.observation import ProcessedObservation, masked_crop
from waldo.prior import (
    REGISTRATIONS,
    RegistrationPrior,
    best_registration,
    model_reference,
    prior_features,
    registration_runs,
)
from waldo.sampling import (
    farthest_point_sampling,
    inverse_distance_interpolate,
    pad_indices,
    sample_without_replacement,
    weighted_farthest_point_sampling,
)
from waldo.types import ObjectModel

__all__ = [
    "ObservedCloud",
    "ModelCloud",
    "DenseSet",
    "observed_cloud",
    "model_cloud",
    "images_to_tensor",
    "as_tensor",
    "embed_observation",
    "embed_model",
    "visibility_from_coarse",
    "select_dense",
    "dense_set",
    "dense_logits_under_poses",
    "observation_prior",
    "observation_registrations",
    "prior_pose_tensors",
    "coarse_prior_features",
]


@dataclass(frozen=True)
class ObservedCloud:
    """Observed points, normalised. points/normals (No, 3) float32 (camera axes, centred),
    rgb (No, 3) float32 in [0, 1], uv (No, 2) float32 crop pixels, crop (S, S, 3) uint8,
    descriptors (No, D) float32 training-free FPFH (D = 0 when the config has none)."""

    points: np.ndarray
    normals: np.ndarray
    rgb: np.ndarray
    uv: np.ndarray
    crop: np.ndarray
    centroid_mm: np.ndarray
    radius_mm: float
    descriptors: np.ndarray


@dataclass(frozen=True)
class ModelCloud:
    """Model points, normalised (model frame / radius). points/normals (Nm, 3) float32, rgb
    (Nm, 3) float32, view (Nm,) int64 into ``crops`` (V, S, S, 3) uint8, uv (Nm, 2) crop pixels,
    descriptors (Nm, D) float32 (computed once per object on all its points, then indexed)."""

    points: np.ndarray
    normals: np.ndarray
    rgb: np.ndarray
    view: np.ndarray
    uv: np.ndarray
    crops: np.ndarray
    radius_mm: float
    descriptors: np.ndarray


def observed_cloud(
    processed: ProcessedObservation, n_points: int, rng: np.random.Generator, descriptor_radii: tuple[float, ...] = ()
) -> ObservedCloud:
    """Resample the processed observation to exactly ``n_points`` (random subset, or all points
    padded by repeats when fewer: tiny masks are kept, not dropped). Descriptors are computed on
    the distinct resampled points (repeats would bias the FPFH histograms), then spread."""
    N = len(processed.points_mm)
    idx = rng.choice(N, size=n_points, replace=False) if N > n_points else pad_indices(np.arange(N), n_points, rng)
    points = processed.points_norm[idx]
    normals = processed.normals[idx].astype(np.float32)
    if descriptor_radii:
        uniq, inverse = np.unique(idx, return_inverse=True)
        desc = fpfh_descriptors(processed.points_norm[uniq], processed.normals[uniq], descriptor_radii)[inverse.ravel()]
    else:
        desc = np.zeros((n_points, 0), dtype=np.float32)
    return ObservedCloud(
        points=points,
        normals=normals,
        descriptors=desc,
        rgb=(processed.rgb[idx].astype(np.float32) / 255.0),
        uv=processed.uv_crop[idx],
        crop=processed.crop,
        centroid_mm=processed.centroid_mm,
        radius_mm=processed.radius_mm,
    )


def model_cloud(
    model: ObjectModel,
    n_points: int,
    image_size: int,
    rng: np.random.Generator,
    views: np.ndarray | None = None,
    descriptor_radii: tuple[float, ...] = (),
) -> ModelCloud:
    """Model points (optionally only those seen from ``views``) resampled to ``n_points``, with the
    masked template crops their features are read from."""
    if not model.templates:
        raise ObservationError(f"object {model.obj_id} has no templates; build it with waldo.templates.prepare_object_model")
    view_ids = np.arange(len(model.templates)) if views is None else np.unique(np.asarray(views, dtype=np.int64))
    keep = np.flatnonzero(np.isin(model.point_view.astype(np.int64), view_ids))
    if len(keep) == 0:
        raise ObservationError(f"object {model.obj_id}: no model point comes from views {view_ids.tolist()}")
    idx = keep[rng.choice(len(keep), size=n_points, replace=False)] if len(keep) > n_points else pad_indices(keep, n_points, rng)
    remap = -np.ones(len(model.templates), dtype=np.int64)
    remap[view_ids] = np.arange(len(view_ids))
    crops, uv = [], np.zeros((n_points, 2), dtype=np.float32)
    pts_mm = model.points_mm[idx].astype(np.float64)
    pv = model.point_view[idx].astype(np.int64)
    for v in view_ids:
        tv = model.templates[v]
        crop, box = masked_crop(tv.rgb, tv.mask, image_size)
        crops.append(crop)
        sel = pv == v
        if sel.any():
            p_cam = pts_mm[sel] @ tv.R_cam_obj.T + tv.t_cam_obj_mm
            u = tv.K[0, 0] * p_cam[:, 0] / p_cam[:, 2] + tv.K[0, 2]
            vv = tv.K[1, 1] * p_cam[:, 1] / p_cam[:, 2] + tv.K[1, 2]
            scale = image_size / box.side
            uv[sel] = np.stack([(u - box.x0) * scale, (vv - box.y0) * scale], axis=1)
    r = model.radius_mm
    return ModelCloud(
        points=(pts_mm / r).astype(np.float32),
        normals=model.normals[idx].astype(np.float32),
        rgb=model.point_rgb[idx].astype(np.float32) / 255.0,
        view=remap[pv],
        uv=uv,
        crops=np.stack(crops),
        radius_mm=r,
        descriptors=(
            model_descriptors(model, descriptor_radii)[idx] if descriptor_radii else np.zeros((n_points, 0), dtype=np.float32)
        ),
    )


def images_to_tensor(images: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """(M, S, S, 3) uint8 -> (M, 3, S, S) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(images)).to(device).permute(0, 3, 1, 2).float() / 255.0


def as_tensor(x: np.ndarray, device: torch.device | str) -> torch.Tensor:
    """A contiguous copy of ``x`` as a tensor on ``device`` (dtype kept)."""
    return torch.as_tensor(np.ascontiguousarray(x), device=device)


def embed_observation(net: WaldoNet, obs: ObservedCloud, device: torch.device | str = "cpu") -> torch.Tensor:
    """(1, No, width) embeddings of the observed points: one backbone pass on the crop."""
    fmap = net.encode_images(images_to_tensor(obs.crop[None], device))
    N = len(obs.points)
    return net.point_features(
        fmap, torch.zeros(1, N, dtype=torch.long, device=device), as_tensor(obs.uv, device)[None], as_tensor(obs.rgb, device)[None],
        as_tensor(obs.descriptors, device)[None],
    )


def embed_model(net: WaldoNet, model: ModelCloud, device: torch.device | str = "cpu", chunk: int = 8) -> torch.Tensor:
    """(1, Nm, width) embeddings of the model points; templates go through the backbone in chunks
    of ``chunk`` so memory stays bounded."""
    maps = [net.encode_images(images_to_tensor(model.crops[i : i + chunk], device)) for i in range(0, len(model.crops), chunk)]
    fmap = torch.cat(maps, dim=0)
    return net.point_features(
        fmap, as_tensor(model.view, device)[None], as_tensor(model.uv, device)[None], as_tensor(model.rgb, device)[None],
        as_tensor(model.descriptors, device)[None],
    )


def visibility_from_coarse(
    logits: torch.Tensor,
    obs_coarse: np.ndarray,
    model_coarse: np.ndarray,
    obs_points: np.ndarray,
    model_points: np.ndarray,
    k: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Visibility (1 - P(bg) / 1 - P(occluded)) of every observed / model point.

    logits: (1+Nc, 1+Nc) coarse logits of one instance; obs_coarse / model_coarse: (Nc, 3) coarse
    point positions; obs_points / model_points: the full clouds. The token probabilities of the
    coarse points are interpolated with normalised inverse-distance weights over the k nearest
    coarse points. Returns (No,), (Nm,) float64 in [0, 1].
    """
    p_bg, p_oc = token_probabilities(logits[None].detach().float())
    vis_o = inverse_distance_interpolate(obs_points, obs_coarse, 1.0 - p_bg[0].cpu().numpy(), k=k)
    vis_m = inverse_distance_interpolate(model_points, model_coarse, 1.0 - p_oc[0].cpu().numpy(), k=k)
    return np.clip(vis_o, 0.0, 1.0), np.clip(vis_m, 0.0, 1.0)


def select_dense(
    points: np.ndarray, visibility: np.ndarray | None, n: int, config: WaldoConfig, rng: np.random.Generator
) -> np.ndarray:
    """(n,) dense-set indices: farthest-point samples (``sampling="uniform"``) or, with
    ``sampling="dynamic"``, a draw without replacement proportional to visibility (floored so
    every point stays drawable) raised to ``pipeline.visibility_power``; with
    ``sampling_method="fps"`` farthest-point sampling with distances scaled by those weights."""
    p = config.pipeline
    if p.sampling == "uniform" or visibility is None:
        return farthest_point_sampling(points, n, rng)
    weights = np.maximum(visibility, p.visibility_floor) ** p.visibility_power
    if p.sampling_method == "fps":
        return weighted_farthest_point_sampling(points, weights, n, rng)
    return sample_without_replacement(weights, n, rng, method=p.sampling_method)


@dataclass(frozen=True)
class DenseSet:
    """One side's dense points with everything that does not depend on the hypothesis pose.

    points/normals (Nd, 3) numpy; emb (1, Nd, width); groups: per SA scale (Nd, S) int64;
    sparse (Ns,) int64 into the dense set; geo (1, Ns, Ns, E) geometric structure embedding.
    """

    points: np.ndarray
    normals: np.ndarray
    emb: torch.Tensor
    groups: tuple[np.ndarray, ...]
    sparse: np.ndarray
    geo: torch.Tensor


def dense_set(
    net: WaldoNet,
    points: np.ndarray,
    normals: np.ndarray,
    emb: torch.Tensor,
    config: WaldoConfig,
    rng: np.random.Generator,
    device: torch.device | str = "cpu",
) -> DenseSet:
    """Hypothesis-independent inputs of one dense side (groups, sparse subset and its geometry)."""
    m = config.matcher
    groups = tuple(ball_query(points, r, s) for r, s in zip(m.sa_radii, m.sa_samples, strict=True))
    sparse = farthest_point_sampling(points, m.sparse_points, rng)
    geo = net.dense_geometry(as_tensor(points[sparse], device)[None], as_tensor(normals[sparse], device)[None])
    return DenseSet(points=points, normals=normals, emb=emb, groups=groups, sparse=sparse, geo=geo)


def dense_logits_under_poses(
    net: WaldoNet,
    obs: DenseSet,
    model: DenseSet,
    R: torch.Tensor,
    t: torch.Tensor,
    all_blocks: bool = False,
    device: torch.device | str = "cpu",
) -> list[torch.Tensor]:
    """Dense logits for B hypotheses (R (B, 3, 3), t (B, 3)) as one batch: (B, 1+Nd, 1+Nd) per block.

    Observed points and normals are moved into the model frame by each hypothesis
    (q = R^T (p - t)) before the positional encoding.
    """
    B = R.shape[0]
    p = as_tensor(obs.points, device).float()
    n = as_tensor(obs.normals, device).float()
    q = (p[None] - t[:, None]) @ R  # row-vector form of R^T (p - t)
    qn = n[None] @ R

    def ex(x: torch.Tensor) -> torch.Tensor:
        return x.expand(B, *x.shape[1:])

    # model-side tensors and the sparse geometry keep batch 1: shared by all hypotheses
    return net.dense_logits(
        obs.emb, q, qn, [ex(as_tensor(g, device)[None]) for g in obs.groups],
        model.emb, as_tensor(model.points, device)[None].float(), as_tensor(model.normals, device)[None].float(),
        [as_tensor(g, device)[None] for g in model.groups],
        ex(as_tensor(obs.sparse, device)[None]), ex(as_tensor(model.sparse, device)[None]), obs.geo, model.geo,
        all_blocks=all_blocks,
    )


def observation_registrations(
    obs: ObservedCloud, model: ObjectModel, config: WaldoConfig, rng: np.random.Generator, overlap: bool = True
) -> list[RegistrationPrior] | None:
    """Every run of the registration prior of ``obs`` against the whole ``model``
    (``waldo.prior.registration_runs``, the config's recipe and run count), or None when the
    config's network reads no prior. The RANSAC seed is drawn from ``rng``; with
    ``pipeline.stages="network_only"`` it is drawn and no run is made (an empty list). overlap:
    ``registration_runs``' ``overlap_icp``."""
    if not config.matcher.registration_prior:
        return None
    p = config.pipeline
    ref_pts, ref_nrm = model_reference(model)
    seed = int(rng.integers(2**31 - 1))
    if p.stages == "network_only":  # withheld: the draws after it stay those of a failed prior
        return []
    normals = obs.normals
    if p.prior_normals == "pca":  # the camera sits at the origin of the camera frame: -centroid / radius here
        normals = fitted_normals(obs.points, -np.asarray(obs.centroid_mm, dtype=np.float64) / obs.radius_mm, p.prior_normal_radius)
    return registration_runs(
        obs.points, normals, ref_pts, ref_nrm, p.prior_runs, seed, REGISTRATIONS[p.prior_registration], p.prior_stop_above,
        overlap_icp=overlap,
    )


def observation_prior(
    obs: ObservedCloud, model: ObjectModel, config: WaldoConfig, rng: np.random.Generator, overlap: bool = True
) -> RegistrationPrior | None:
    """The registration prior of ``obs`` against the whole ``model`` (``waldo.prior``): the best of
    ``observation_registrations``, ``NO_PRIOR`` when none registered or the prior is withheld
    (``pipeline.stages="network_only"``), None when the config's network reads none."""
    runs = observation_registrations(obs, model, config, rng, overlap)
    return None if runs is None else best_registration(runs)


def coarse_prior_features(
    prior: RegistrationPrior | None,
    obs_points: np.ndarray,
    model_points: np.ndarray,
    obs_coarse: np.ndarray,
    model_coarse: np.ndarray,
    model_tree: cKDTree | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """(Nc, PRIOR_DIM) features of the coarse observed / model points, their closeness measured
    against the whole observed / model cloud given (None without a prior). ``model_tree``: a
    prebuilt ``cKDTree`` of ``model_points`` (inference keeps one per object)."""
    if prior is None:
        return None
    return (
        prior_features(prior, obs_points[obs_coarse], "obs", model_points if model_tree is None else model_tree),
        prior_features(prior, model_points[model_coarse], "model", obs_points),
    )


def prior_pose_tensors(
    priors: list[RegistrationPrior | None], device: torch.device | str = "cpu"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The priors' poses as the network's ``prior_pose``: R (B, 3, 3), t (B, 3), found (B,)
    float32 (a missing or failed prior: identity, zero and found 0, so its kernel adds nothing)."""
    R = np.stack([np.eye(3) if p is None else np.asarray(p.R) for p in priors]).astype(np.float32)
    t = np.stack([np.zeros(3) if p is None else np.asarray(p.t) for p in priors]).astype(np.float32)
    found = np.asarray([0.0 if p is None or not p.found else 1.0 for p in priors], dtype=np.float32)
    return as_tensor(R, device), as_tensor(t, device), as_tensor(found, device)
