"""``WaldoEstimator``: the full inference pipeline (implements ``waldo.types.Estimator``).

observation -> points + crop -> backbone -> coarse matching (196 points per side, tokens) ->
K hypotheses (Eq. 3) -> occlusion probabilities -> dense sampling (dynamic or uniform) ->
dense matching of the K hypotheses as one batch -> weighted SVD -> N refinement steps ->
estimates ranked by post-refinement confidence (``pipeline.pose_ranking="confidence"``) or by
Eq. 3 re-evaluated on the refined poses (``"fit"``); ``PoseEstimate.score`` is that ranking key.
With ``pipeline.refine_guard`` a hypothesis keeps its pose from before the dense pass when that
pass worsens its Eq. 3 fit (the coarse hypotheses, sharpened by the prior's kernel, are often
more precise than the under-trained dense stage's refinements). ``pipeline.prior_hypothesis``
adds the registration prior's own pose to the hypotheses.

``pipeline.stages`` separates the two pose sources: ``"prior_only"`` (the ``waldo-nonet`` preset)
computes the registration prior's runs as the full pipeline does (same observation processing,
same draws, same RANSAC seeds) and returns every run's pose ranked by the fit score, never calling
the network (nor embedding the model's templates); ``"network_only"`` (``waldo-noprior``) withholds
the prior: one coarse pass with ``NO_PRIOR``, as for an observation whose prior failed.

The ``sam6d`` preset runs the same code with WALDO's extensions switched off. Model-side work
(template backbone passes, model embeddings) is done once per object and cached in memory,
keyed by the object's mesh hash, so the per-instance cost is one crop.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from waldo.checkpoint import default_weights_path, load_checkpoint
from waldo.config import PRESET_WEIGHTS, WaldoConfig, preset
from waldo.depth_refinement import icp_refine
from waldo.embedding_cache import embedding_path, load_embedding, network_digest, store_embedding
from waldo.errors import WaldoError, WeightsError
from waldo.hypotheses import Hypotheses, best_fitting, coarse_hypotheses, pose_from_assignment
from waldo.matching import (
    DenseSet,
    ModelCloud,
    ObservedCloud,
    coarse_prior_features,
    dense_logits_under_poses,
    dense_set,
    embed_model,
    embed_observation,
    model_cloud,
    observation_prior,
    observation_registrations,
    observed_cloud,
    prior_pose_tensors,
    select_dense,
    visibility_from_coarse,
)
from waldo.model.factory import build_network
from waldo.model.network import WaldoNet
from waldo.observation import process_observation
from waldo.prior import NO_PRIOR, RegistrationPrior, model_reference
from waldo.sampling import farthest_point_sampling
from waldo.types import EstimateDiagnostics, NoEstimate, ObjectModel, Observation, PoseEstimate
from waldo.verification import PoseFit, consistency_tolerance_mm

__all__ = ["AssignmentOverride", "AssignmentQuery", "PreparedModel", "WaldoEstimator", "resolve_network"]

logger = logging.getLogger(__name__)



@contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    """torch's intra-op thread count set to at most ``n`` for the block, then restored."""
    before = torch.get_num_threads()
    if n < before:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


@dataclass(frozen=True)
class AssignmentQuery:
    """What an ``AssignmentOverride`` is asked: the logits (B, 1+No, 1+Nm) for these points.

    stage: "coarse" or "dense". obs_points: (B, No, 3) normalised observation frame (mm =
    points * radius_mm + centroid_mm); model_points: (B, Nm, 3) model frame / radius_mm.
    """

    stage: str
    obs_points: torch.Tensor
    model_points: torch.Tensor
    centroid_mm: np.ndarray
    radius_mm: float


#: Replaces the network's assignment (tests inject the true correspondences this way).
AssignmentOverride = Callable[[AssignmentQuery], torch.Tensor]


@dataclass(frozen=True)
class PreparedModel:
    """Per-object cache: the model cloud, its embeddings (1, Nm, width), coarse indices (Nc,),
    the coarse set's geometric structure embedding, and (uniform sampling only) the dense set.
    With ``pipeline.stages="prior_only"`` only the cloud and its tree: the network is not run."""

    cloud: ModelCloud
    emb: torch.Tensor | None
    coarse_idx: np.ndarray | None
    coarse_geo: torch.Tensor | None
    dense: DenseSet | None
    prep_time_s: float
    tree: cKDTree  # of cloud.points, for the "fit" pose ranking


def resolve_network(
    config: WaldoConfig, weights: str | Path | WaldoNet | None, seed: int = 0
) -> tuple[WaldoNet, WaldoConfig, str]:
    """The network for ``weights``: a ``WaldoNet``, a checkpoint path, ``"random"`` (explicit
    random initialisation, for smoke tests), or None (the shipped ``waldo/weights/<preset>.pt``).
    Loaded weights keep their own architecture (image size, widths, descriptors), with ``config``'s
    inference switches. Returns (net, config, description). Missing default weights raise
    ``WeightsError``."""
    if isinstance(weights, WaldoNet):
        return weights.eval(), config, "in-memory network"
    if isinstance(weights, str) and weights == "random":
        logger.warning("using RANDOM weights for %s: estimates are meaningless (smoke tests only)", config.name)
        return build_network(config, seed).eval(), config, "random"
    if weights is None:
        path = default_weights_path(PRESET_WEIGHTS.get(config.name, config.name))
        if not path.is_file():
            raise WeightsError(
                f"no trained weights exist for {config.name!r} (looked for {path}); train them with "
                f"`waldo-bench train --preset {config.name} --out DIR` and pass --weights DIR/<checkpoint>.pt, "
                "or pass --weights random explicitly for a smoke test"
            )
        weights = path
    # The weights keep the architecture they were trained with (a preset's architecture is what
    # `waldo-bench train` builds next); the preset contributes the inference switches.
    net, cfg, _ = load_checkpoint(weights, config, adopt_architecture=True)
    return net, cfg, str(weights)


class WaldoEstimator:
    """WALDO (or SAM-6D with ``config="sam6d"``) as an ``Estimator``.

    config: a ``WaldoConfig`` or preset name. weights: see ``resolve_network``. seed: every
    random choice (point subsets, sampling, hypotheses) derives from (seed, scene, image,
    object), so results do not depend on the order instances are processed in.
    assignment_override: replaces the network's assignment (tests inject true correspondences).
    overlap: each registration-prior run's ICP runs in a thread beside the next run's RANSAC
    (``waldo.prior.registration_runs``' ``overlap_icp``). The estimates are the same bit for bit
    either way; False runs the prior's stages one after the other (the timing reference of
    ``bench.probes.overlap_probe``).
    """

    def __init__(
        self,
        config: WaldoConfig | str = "waldo",
        weights: str | Path | WaldoNet | None = None,
        seed: int = 0,
        device: str = "cpu",
        assignment_override: AssignmentOverride | None = None,
        overlap: bool = True,
    ) -> None:
        cfg = preset(config) if isinstance(config, str) else config
        self.net, self.config, self.weights_description = resolve_network(cfg, weights, seed)
        self.net.to(device)
        self.device = device
        self.seed = seed
        self.name = self.config.name
        self.assignment_override = assignment_override
        self.overlap = overlap
        self._models: dict[tuple[int, str], PreparedModel] = {}
        # a network from a weights file is a reusable artefact: its template embeddings go to disk
        self._cache_embeddings = isinstance(weights, str | Path | None) and weights != "random"
        self._net_digest: str | None = None
        #: observation points, background probabilities and coarse hypotheses of the last estimate
        self.last_diagnostics: EstimateDiagnostics | None = None

    # ------------------------------------------------------------------ model side
    def prepare(self, model: ObjectModel) -> PreparedModel:
        """Model cloud + embeddings for ``model``, computed once per object and cached."""
        key = (model.obj_id, model.mesh_hash or str(id(model)))
        cached = self._models.get(key)
        if cached is not None:
            return cached
        t0 = time.perf_counter()
        rng = np.random.default_rng([self.seed, 7, model.obj_id])
        cloud = model_cloud(
            model, self.config.pipeline.model_points, self.config.backbone.image_size, rng,
            descriptor_radii=self.config.matcher.descriptor_radii,
        )
        tree = cKDTree(cloud.points.astype(np.float64))
        if self.config.pipeline.stages == "prior_only":  # the fit score reads the cloud; nothing else runs
            prepared = PreparedModel(cloud, None, None, None, None, time.perf_counter() - t0, tree)
            self._models[key] = prepared
            return prepared
        with torch.inference_mode():
            emb = self._model_embedding(cloud)
            coarse_idx = farthest_point_sampling(cloud.points, self.config.matcher.coarse_points, rng)
            dev = self.device
            coarse_geo = self.net.coarse_geometry(
                torch.as_tensor(cloud.points[coarse_idx], device=dev)[None], torch.as_tensor(cloud.normals[coarse_idx], device=dev)[None]
            )
            dense = None
            if self.config.pipeline.sampling == "uniform":  # static samples: the same for every instance
                d_m = select_dense(cloud.points, None, self.config.matcher.dense_points, self.config, rng)
                dense = dense_set(self.net, cloud.points[d_m], cloud.normals[d_m], emb[:, d_m], self.config, rng, dev)
        prepared = PreparedModel(
            cloud=cloud, emb=emb, coarse_idx=coarse_idx, coarse_geo=coarse_geo, dense=dense,
            prep_time_s=time.perf_counter() - t0, tree=tree,
        )
        self._models[key] = prepared
        return prepared

    def _model_embedding(self, cloud: ModelCloud) -> torch.Tensor:
        """``embed_model`` of the templates, through the disk cache when the network came from a
        weights file (``waldo.embedding_cache``; an assignment override needs no embedding cached)."""
        if not self._cache_embeddings:
            return embed_model(self.net, cloud, self.device)
        if self._net_digest is None:
            self._net_digest = network_digest(self.net)
        path = embedding_path(self._net_digest, cloud)
        cached = load_embedding(path)
        if cached is not None:
            return cached.to(self.device)
        emb = embed_model(self.net, cloud, self.device)
        store_embedding(path, emb)
        return emb

    # ------------------------------------------------------------------ per instance
    def estimate(self, observation: Observation, model: ObjectModel) -> list[PoseEstimate] | NoEstimate:
        """Ranked estimates (best first; one per hypothesis: K of them, ``pooled_hypotheses`` when
        both coarse passes ran, one more with the prior's hypothesis; with ``stages="prior_only"``
        one per registration run) or ``NoEstimate``."""
        with torch.inference_mode():
            return self._estimate(observation, model)

    def _logits(
        self, stage: str, compute: Callable[[], list[torch.Tensor]], pts_o: torch.Tensor, pts_m: torch.Tensor, obs: ObservedCloud
    ) -> torch.Tensor:
        if self.assignment_override is not None:
            return self.assignment_override(AssignmentQuery(stage, pts_o, pts_m, obs.centroid_mm, obs.radius_mm))
        return compute()[-1]

    def _estimate(self, observation: Observation, model: ObjectModel) -> list[PoseEstimate] | NoEstimate:
        cfg, p = self.config, self.config.pipeline
        self.last_diagnostics = None
        timings: dict[str, float] = {}
        t_start = time.perf_counter()
        first_use = (model.obj_id, model.mesh_hash or str(id(model))) not in self._models
        prepared = self.prepare(model)
        if first_use:  # reported apart: paid once per object, not per instance
            timings["model_preparation"] = prepared.prep_time_s
        t_start = time.perf_counter()
        t0 = time.perf_counter()
        rng = np.random.default_rng([self.seed, observation.scene_id, observation.im_id, observation.obj_id])
        processed = process_observation(
            observation, model.radius_mm, rng, cfg.backbone.image_size, radius_filter_scale=p.radius_filter_scale
        )
        if isinstance(processed, str):
            timings["total"] = time.perf_counter() - t_start
            return NoEstimate(obj_id=observation.obj_id, reason=processed, timings_s=timings)
        obs = observed_cloud(processed, p.observed_points, rng, cfg.matcher.descriptor_radii)
        obs_ci = farthest_point_sampling(obs.points, cfg.matcher.coarse_points, rng)
        timings["preparation"] = time.perf_counter() - t0
        if p.stages == "prior_only":  # the draws so far are the full pipeline's, so the RANSAC seed is too
            return self._estimate_prior_only(observation, model, prepared, obs, rng, timings, t_start)

        def timed_prior() -> tuple[RegistrationPrior | None, float]:
            t1 = time.perf_counter()
            return observation_prior(obs, model, cfg, rng, self.overlap), time.perf_counter() - t1

        dev = self.device
        mdl = prepared.cloud
        mdl_ci = prepared.coarse_idx
        # the network path: prepare() filled what prior_only leaves out
        assert mdl_ci is not None and prepared.emb is not None
        mdl_emb = prepared.emb
        pts_oc = torch.as_tensor(obs.points[obs_ci], device=dev)
        pts_mc = torch.as_tensor(mdl.points[mdl_ci], device=dev)
        obs_nrm_c = torch.as_tensor(obs.normals[obs_ci], device=dev)[None]
        mdl_nrm_c = torch.as_tensor(mdl.normals[mdl_ci], device=dev)[None]
        # The prior's Open3D registration runs on one core (reproducible RANSAC) in a thread beside
        # the image backbone (torch's kernels release the GIL). Nothing else touches ``rng`` until
        # it is joined, so the draws stay in the same order. Meanwhile torch leaves that core to
        # the prior: on 2 cores a second torch thread only contends with it (backbone 51 -> 36 ms,
        # backbone + prior 104 -> 90 ms), and the results are the same bit for bit.
        registers = cfg.matcher.registration_prior and p.stages != "network_only"
        threads = torch.get_num_threads() - 1 if registers else torch.get_num_threads()
        with ThreadPoolExecutor(max_workers=1) as pool, _torch_threads(max(1, threads)):
            prior_job = pool.submit(timed_prior)
            t0 = time.perf_counter()
            emb_o = embed_observation(self.net, obs, self.device)
            timings["backbone"] = time.perf_counter() - t0
            # the observed side's geometric embedding, shared by both coarse passes (an override
            # needs none); it needs no prior, so it fills the wait for one
            geo_o = None if self.assignment_override is not None else self.net.coarse_geometry(pts_oc[None], obs_nrm_c)
            prior, prior_s = prior_job.result()
        if registers:
            timings["prior"] = prior_s  # overlapped with the backbone: the stages sum to more than total

        # Eq. 3 on every observed point against the whole model cloud; with fit_score "eq3_depth",
        # times the squared depth consistency (waldo.verification.PoseFit, shared with waldo.rerank)
        fit = self._pose_fit(observation, model, prepared, obs)
        consistency = fit.consistency

        def coarse_pass(prior_: RegistrationPrior | None) -> torch.Tensor:
            feats = coarse_prior_features(prior_, obs.points, mdl.points, obs_ci, mdl_ci, prepared.tree)
            prior_o, prior_m = (None, None) if feats is None else (torch.as_tensor(f, device=dev)[None] for f in feats)
            return self._logits(
                "coarse",
                lambda: self.net.coarse_logits(
                    emb_o[:, obs_ci], pts_oc[None], obs_nrm_c, mdl_emb[:, mdl_ci], pts_mc[None], mdl_nrm_c,
                    all_blocks=False, geo_m=prepared.coarse_geo, prior_o=prior_o, prior_m=prior_m,
                    prior_pose=prior_pose_tensors([prior_], dev) if cfg.matcher.prior_kernel else None,
                    geo_o=geo_o,
                ),
                pts_oc[None], pts_mc[None], obs,
            )[0]

        def draw(logits: torch.Tensor) -> Hypotheses:
            return coarse_hypotheses(
                logits.float().cpu(), pts_oc.cpu(), pts_mc.cpu(), p.hypotheses, gen,
                n_samples=p.hypothesis_samples, n_keep=p.hypothesis_keep, power=p.hypothesis_score_power,
                min_sep_deg=p.hypothesis_min_sep_deg, min_sep_t=p.hypothesis_min_sep_t, fg_threshold=p.outlier_mask_prob,
            )

        t0 = time.perf_counter()
        coarse = coarse_pass(prior)
        timings["coarse"] = time.perf_counter() - t0
        if p.fit_token_weights > 0:  # every fit from here on weighs the observed points by the first pass's P(foreground)
            fg_o, _ = visibility_from_coarse(
                coarse, obs.points[obs_ci], mdl.points[mdl_ci], obs.points, mdl.points, p.interpolation_k
            )
            fit.obs_weights = (1.0 - p.fit_token_weights) + p.fit_token_weights * fg_o

        t0 = time.perf_counter()
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        hyp = draw(coarse)
        tokens = coarse  # the assignment whose occlusion tokens drive dynamic sampling
        coarse_fit = None  # the hypotheses' fit scores, when pooling computed them
        if p.prior_free_pass and prior is not None and prior.found:
            agreement = consistency(hyp.R.float(), hyp.t.float())  # once: the fit and the skip gate read it
            coarse_fit = fit(hyp.R, hyp.t, agreement)
            # the second pass is skipped when the first pass's best pose already agrees with the depth map
            if agreement[int(torch.argmax(coarse_fit))] <= p.prior_free_skip_above:
                t1 = time.perf_counter()
                coarse_free = coarse_pass(NO_PRIOR)
                timings["coarse_prior_free"] = time.perf_counter() - t1
                free = draw(coarse_free)
                free_fit = fit(free.R, free.t)
                if p.visibility_pass == "best" and free_fit.max() > coarse_fit.max():
                    tokens = coarse_free
                keep = p.pooled_hypotheses or p.hypotheses
                hyp, coarse_fit = best_fitting([hyp, free], torch.cat([coarse_fit, free_fit]), keep)
        if p.prior_hypothesis and prior is not None and prior.found:
            coarse_fit = None
            hyp = Hypotheses(
                R=torch.cat([hyp.R, torch.as_tensor(prior.R, dtype=hyp.R.dtype)[None]]),
                t=torch.cat([hyp.t, torch.as_tensor(prior.t, dtype=hyp.t.dtype)[None]]),
                scores=torch.cat([hyp.scores, hyp.scores.new_zeros(1)]),
            )
        timings["hypotheses"] = time.perf_counter() - t0 - timings.get("coarse_prior_free", 0.0)

        t0 = time.perf_counter()
        vis_o = vis_m = None
        if p.sampling == "dynamic":
            vis_o, vis_m = visibility_from_coarse(
                tokens, obs.points[obs_ci], mdl.points[mdl_ci], obs.points, mdl.points, p.interpolation_k
            )
        n_dense = cfg.matcher.dense_points
        d_o = select_dense(obs.points, vis_o, n_dense, cfg, rng)
        dense_o: DenseSet = dense_set(self.net, obs.points[d_o], obs.normals[d_o], emb_o[:, d_o], cfg, rng, dev)
        if prepared.dense is not None:
            dense_m = prepared.dense
        else:
            d_m = select_dense(mdl.points, vis_m, n_dense, cfg, rng)
            dense_m = dense_set(self.net, mdl.points[d_m], mdl.normals[d_m], prepared.emb[:, d_m], cfg, rng, dev)
        timings["dense_sampling"] = time.perf_counter() - t0
        if p.consistency_tokens > 0 and fit.with_depth:
            # from here on the depth check reads the tokens: occluded surface the network sees
            # counts against a pose (the fits computed so far did not, so they are made again)
            if vis_m is None:
                _, vis_m = visibility_from_coarse(
                    tokens, obs.points[obs_ci], mdl.points[mdl_ci], obs.points, mdl.points, p.interpolation_k
                )
            fit.behind_weights = p.consistency_tokens * vis_m
            coarse_fit = None

        R, t = hyp.R.to(dev), hyp.t.to(dev)
        refined = None  # with dense_keep_within: the hypotheses the dense pass refines (the rest keep their coarse pose)
        if p.dense_keep_within > 0 and p.pose_ranking == "fit" and R.shape[0] > 1:
            coarse_fit = fit(hyp.R, hyp.t) if coarse_fit is None else coarse_fit
            refined = torch.nonzero(coarse_fit >= p.dense_keep_within * coarse_fit.max()).flatten()
            R, t = R[refined.to(dev)], t[refined.to(dev)]
        K = R.shape[0]
        pts_od = torch.as_tensor(dense_o.points, device=dev)[None].expand(K, -1, -1)
        pts_md = torch.as_tensor(dense_m.points, device=dev)[None].expand(K, -1, -1)
        result = None
        for step in range(p.refine_steps):
            t0 = time.perf_counter()
            R_cur, t_cur = R, t
            logits = self._logits(
                "dense",
                lambda R_cur=R_cur, t_cur=t_cur: dense_logits_under_poses(  # type: ignore[misc]  # bound per step
                    self.net, dense_o, dense_m, R_cur, t_cur, False, dev),
                pts_od, pts_md, obs,
            )
            result = pose_from_assignment(
                logits.float(), pts_od.float(), pts_md.float(), p.inlier_threshold, p.svd_weights,
                p.svd_correspondence, p.svd_trim_iters,
            )
            R, t = result.R, result.t
            timings[f"dense_step_{step + 1}"] = time.perf_counter() - t0
        if result is None:  # unreachable: the config validates refine_steps >= 1
            raise WaldoError("pipeline.refine_steps must be >= 1")
        if p.pose_ranking == "fit":  # Eq. 3 (fit_score) on the refined poses
            ranking = fit(R, t)
            if refined is not None and coarse_fit is not None:  # the unrefined ones rank by their coarse fit
                R_all, t_all, ranking_all = hyp.R.to(R).clone(), hyp.t.to(t).clone(), coarse_fit.to(ranking).clone()
                R_all[refined.to(R.device)], t_all[refined.to(t.device)], ranking_all[refined] = R, t, ranking
                R, t, ranking = R_all, t_all, ranking_all
            if p.refine_guard:  # a hypothesis the dense pass fits worse keeps its coarse pose
                before = fit(hyp.R, hyp.t) if coarse_fit is None else coarse_fit
                worse = before > ranking
                R = torch.where(worse.to(R.device)[:, None, None], hyp.R.to(R), R)
                t = torch.where(worse.to(t.device)[:, None], hyp.t.to(t), t)
                ranking = torch.maximum(ranking, before)
            if p.depth_refinement:
                t0 = time.perf_counter()
                ref_pts, ref_nrm = model_reference(model)
                R_icp, t_icp = icp_refine(R.double().cpu().numpy(), t.double().cpu().numpy(), obs.points, obs.normals, ref_pts, ref_nrm)
                R, t = torch.as_tensor(R_icp, dtype=R.dtype, device=R.device), torch.as_tensor(t_icp, dtype=t.dtype, device=t.device)
                ranking = fit(R, t)
                timings["depth_refinement"] = time.perf_counter() - t0
        else:
            ranking = result.confidence.float().cpu()
        timings["total"] = time.perf_counter() - t_start
        return self._ranked(observation, obs, hyp, vis_o, R, t, ranking, timings)

    def _pose_fit(self, observation: Observation, model: ObjectModel, prepared: PreparedModel, obs: ObservedCloud) -> PoseFit:
        """The fit score poses are ranked by: Eq. 3 on every observed point against the whole
        model cloud; with fit_score "eq3_depth", times the squared depth consistency
        (waldo.verification.PoseFit, shared with waldo.rerank)."""
        mdl = prepared.cloud
        return PoseFit(
            torch.as_tensor(obs.points), torch.as_tensor(mdl.points), prepared.tree,
            mdl.points.astype(np.float64) * mdl.radius_mm, mdl.normals, obs.centroid_mm, obs.radius_mm,
            observation.depth_m, observation.K, observation.mask, consistency_tolerance_mm(model.diameter_mm),
            with_depth=self.config.pipeline.fit_score == "eq3_depth",
        )

    def _estimate_prior_only(
        self, observation: Observation, model: ObjectModel, prepared: PreparedModel, obs: ObservedCloud,
        rng: np.random.Generator, timings: dict[str, float], t_start: float,
    ) -> list[PoseEstimate] | NoEstimate:
        """``stages="prior_only"``: every registration run's pose, ranked by the fit score."""
        t0 = time.perf_counter()
        runs = observation_registrations(obs, model, self.config, rng, self.overlap) or []
        timings["prior"] = time.perf_counter() - t0
        if not runs:
            timings["total"] = time.perf_counter() - t_start
            return NoEstimate(
                obj_id=observation.obj_id, timings_s=timings,
                reason="registration: too few observed voxels for FPFH-RANSAC (the registration prior found no pose)",
            )
        hyp = Hypotheses(
            R=torch.as_tensor(np.stack([r.R for r in runs]), dtype=torch.float32),
            t=torch.as_tensor(np.stack([r.t for r in runs]), dtype=torch.float32),
            scores=torch.as_tensor([r.fitness for r in runs], dtype=torch.float32),
        )
        t0 = time.perf_counter()
        ranking = self._pose_fit(observation, model, prepared, obs)(hyp.R, hyp.t)
        timings["hypotheses"] = time.perf_counter() - t0
        timings["total"] = time.perf_counter() - t_start
        return self._ranked(observation, obs, hyp, None, hyp.R, hyp.t, ranking, timings)

    def _ranked(
        self, observation: Observation, obs: ObservedCloud, hyp: Hypotheses, vis_o: np.ndarray | None,
        R: torch.Tensor, t: torch.Tensor, ranking: torch.Tensor, timings: dict[str, float],
    ) -> list[PoseEstimate]:
        """The final poses R, t (normalised units) as estimates, best ``ranking`` first; the first
        carries ``timings``. Sets ``last_diagnostics`` (``hyp``: the coarse hypotheses)."""
        scale, centre = obs.radius_mm, obs.centroid_mm
        self.last_diagnostics = EstimateDiagnostics(
            obs_points_cam_mm=np.asarray(obs.points, dtype=np.float64) * scale + centre,
            obs_prob_bg=None if vis_o is None else 1.0 - np.asarray(vis_o, dtype=np.float64),
            hypotheses=tuple(
                (hyp.R[k].double().cpu().numpy(), hyp.t[k].double().cpu().numpy() * scale + centre)
                for k in range(hyp.R.shape[0])
            ),
        )
        order = torch.argsort(ranking, descending=True).tolist()
        estimates = []
        for rank, k in enumerate(order):
            R_k = R[k].double().cpu().numpy()
            t_k = t[k].double().cpu().numpy() * obs.radius_mm + obs.centroid_mm
            estimates.append(
                PoseEstimate(
                    R_cam_obj=R_k,
                    t_cam_obj_mm=t_k,
                    score=float(ranking[k]),
                    obj_id=observation.obj_id,
                    timings_s=dict(timings) if rank == 0 else {},
                )
            )
        return estimates
