# ruff: noqa: E402, ANN001, ANN202, B023 - a probe (docs/design-decisions.md), kept to be rerun
# mypy: disable-error-code="method-assign"
"""Probe: which pose the refinement guard should keep. For every occlusion target of a dataset the
estimator runs once (guard on, as the presets); its K coarse hypotheses and their K dense
refinements are recorded with the observed cloud and the model cloud, and each of the 2K candidate
poses is scored (BOP correctness, VSD included) against the ground truth. Selection rules over the
candidates are then compared offline: the guard as shipped (arg-max of Eq. 3 over all 2K), no guard,
an oracle, and criteria that could replace Eq. 3. It runs the presets with one coarse pass and plain
Eq. 3 (the candidates before the second pass); --prior-free adds the second, prior-free pass by hand.

    python -m bench.probes.guard_probe DATASET PER_DECILE OUT.pkl PRESET[=WEIGHTS] [...] [section.field=value ...]
    python -m bench.probes.guard_probe --report OUT.pkl [...]
"""
import os
import pickle
import sys
from collections import defaultdict

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch
import yaml
from scipy.spatial import cKDTree

import waldo.pipeline as pipeline_mod
import waldo.prior as prior_mod
import waldo.verification as verification_mod
from sim_scenes.bop import BopDataset
from sim_scenes.mesh_render import MeshRenderer
from tasks.evaluation.estimate import estimate_dataset, images_per_decile
from tasks.evaluation.splits import warn_if_test_targets
from tasks.scoring.recall import ScoringModel, pose_correctness, visibility_decile
from waldo.config import preset
from waldo.geometry import invert_rigid
from waldo.pipeline import WaldoEstimator
from waldo.prior import NO_PRIOR


def collect(dataset_dir: str, per_decile: int, method: str, weights: str | None, overrides: dict, prior_free: bool) -> list[dict]:
    # the probe reads the two Eq. 3 calls of the guard (refined, then coarse), so it runs the
    # candidates of the presets before the second pass: one coarse pass, plain Eq. 3 (--prior-free emulates the pool)
    base = {"pipeline.prior_free_pass": False, "pipeline.fit_score": "eq3"}
    if any(overrides.get(k, v) != v for k, v in base.items()):
        raise SystemExit(f"guard_probe needs {base}; use --prior-free for the second pass")
    cfg = preset(method).replace(**{**base, **overrides})
    est = WaldoEstimator(cfg, weights=weights, seed=0)
    calls: list[tuple] = []
    # the pipeline's fit score is waldo.verification.PoseFit (plain Eq. 3 here: fit_score "eq3")
    real_fit = verification_mod.PoseFit.__call__

    def recording_fit(self, R, t, consistency=None):
        scores = real_fit(self, R, t, consistency)
        calls.append((R.double().cpu().numpy().copy(), t.double().cpu().numpy().copy(),
                      self.obs_points.double().cpu().numpy().copy(), scores.double().numpy().copy()))
        return scores

    verification_mod.PoseFit.__call__ = recording_fit
    prior_runs: list[np.ndarray] = []
    real_icp = prior_mod.point_to_plane_icp

    def recording_icp(*a, **k):
        T, icp = real_icp(*a, **k)
        prior_runs.append(np.asarray(T, dtype=np.float64).copy())
        return T, icp

    prior_mod.point_to_plane_icp = recording_icp
    records: list[dict] = []
    clouds: dict[int, np.ndarray] = {}
    inner = est.estimate

    real_prior = pipeline_mod.observation_prior

    def failed_prior(*a, **k):
        return NO_PRIOR

    def estimate(obs, model):
        calls.clear()
        prior_runs.clear()
        out = inner(obs, model)
        if not isinstance(out, list) or len(calls) < 2:
            return out
        (R_ref, t_ref, pts_o, fit_ref), (R_coarse, t_coarse, _, fit_coarse) = calls[0], calls[1]
        diag = est.last_diagnostics
        free = {}
        if prior_free:  # the network's own coarse hypotheses: the same instance with the prior failed
            calls.clear()
            pipeline_mod.observation_prior = failed_prior
            try:
                inner(obs, model)
            finally:
                pipeline_mod.observation_prior = real_prior
            if len(calls) >= 2:
                (Rf_ref, tf_ref, _, ff_ref), (Rf_c, tf_c, _, ff_c) = calls[0], calls[1]
                free = dict(free_R=np.concatenate([Rf_c, Rf_ref]), free_t=np.concatenate([tf_c, tf_ref]),
                            free_fit=np.concatenate([ff_c, ff_ref]))
        scale = model.radius_mm
        centre = diag.hypotheses[0][1] - t_coarse[0] * scale  # t_mm = t * radius + centroid
        clouds.setdefault(model.obj_id, est.prepare(model).cloud.points.astype(np.float64))
        records.append(dict(
            key=(obs.scene_id, obs.im_id, obs.obj_id), scale=scale, centre=centre, obs_pts=pts_o.astype(np.float32),
            R=np.concatenate([R_coarse, R_ref]), t=np.concatenate([t_coarse, t_ref]),
            fit=np.concatenate([fit_coarse, fit_ref]), K=len(R_coarse),
            prior_R=np.array([invert_rigid(T[:3, :3], T[:3, 3])[0] for T in prior_runs]).reshape(-1, 3, 3),
            prior_t=np.array([invert_rigid(T[:3, :3], T[:3, 3])[1] for T in prior_runs]).reshape(-1, 3),
            **free,
        ))
        return out

    est.estimate = estimate
    ds = BopDataset(dataset_dir)
    estimate_dataset(ds, est, targets="occlusion", only_images=images_per_decile(ds, per_decile), progress=True, desc=method)
    verification_mod.PoseFit.__call__ = real_fit
    prior_mod.point_to_plane_icp = real_icp
    # BOP correctness of every candidate pose
    models: dict[int, ScoringModel] = {}
    with MeshRenderer() as renderer:
        for rec in records:
            scene_id, im_id, obj_id = rec["key"]
            if obj_id not in models:
                models[obj_id] = ScoringModel.from_mesh(ds.model_mesh(obj_id), ds.models_info[obj_id])
            gt = next(g for g in ds.gt(scene_id, im_id, masks=False) if g.obj_id == obj_id)
            Kcam, _ = ds.camera(scene_id, im_id)
            depth = ds.depth_m(scene_id, im_id)
            rec["visib"] = gt.visib_fract
            def correct(Rs, ts):
                return np.array([
                    pose_correctness(R, t * rec["scale"] + rec["centre"], gt, models[obj_id], Kcam, depth, renderer).correctness
                    for R, t in zip(Rs, ts, strict=True)
                ])
            rec["correct"] = correct(rec["R"], rec["t"])
            rec["prior_correct"] = correct(rec["prior_R"], rec["prior_t"])
            if "free_R" in rec:
                rec["free_correct"] = correct(rec["free_R"], rec["free_t"])
            rec["cloud"] = clouds[obj_id]
    return records


def _nn(rec: dict, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(H, No) distance of every observed point to the model cloud under each pose."""
    tree = cKDTree(rec["cloud"])
    in_model = np.einsum("hnj,hjk->hnk", rec["obs_pts"][None] - t[:, None], R)
    return tree.query(in_model.reshape(-1, 3), k=1)[0].reshape(len(R), -1)


def candidates(rec: dict) -> tuple[np.ndarray, np.ndarray]:
    """Correctness and Eq. 3 fit of the 2K pipeline candidates followed by the prior's per-run poses."""
    fit_prior = np.zeros(0)
    if len(rec["prior_R"]):
        d = _nn(rec, rec["prior_R"], rec["prior_t"])
        fit_prior = d.shape[1] / d.sum(axis=1).clip(1e-9)
    return np.concatenate([rec["correct"], rec["prior_correct"]]), np.concatenate([rec["fit"], fit_prior])


def criteria(rec: dict) -> dict[str, int]:
    """Index of the chosen candidate (0..K-1 coarse, K..2K-1 refined) under each rule."""
    K, fit = rec["K"], rec["fit"]
    d = _nn(rec, rec["R"], rec["t"])
    correct_all, fit_all = candidates(rec)
    out = {
        "guard (Eq. 3, shipped)": int(np.argmax(fit)),
        "no guard (Eq. 3 over refined)": K + int(np.argmax(fit[K:])),
        "coarse only (Eq. 3 over coarse)": int(np.argmax(fit[:K])),
        "oracle": int(np.argmax(rec["correct"])),
        "Eq. 3 over candidates + the prior's runs": int(np.argmax(fit_all)),
        "oracle over candidates + the prior's runs": int(np.argmax(correct_all)),
    }
    if "free_R" in rec:  # indices past the prior's runs: the prior-free pass's 2K candidates
        n0 = len(correct_all)
        both_fit = np.concatenate([fit_all, rec["free_fit"]])
        both_correct = np.concatenate([correct_all, rec["free_correct"]])
        out["prior-free pass: guard (Eq. 3)"] = n0 + int(np.argmax(rec["free_fit"]))
        out["prior-free pass: oracle"] = n0 + int(np.argmax(rec["free_correct"]))
        out["both passes: Eq. 3 over all"] = int(np.argmax(both_fit))
        out["both passes: oracle"] = int(np.argmax(both_correct))
    for tau in (0.02, 0.04, 0.08):  # inlier share, ties broken by Eq. 3
        score = (d < tau).mean(axis=1) + 1e-6 * fit / fit.max()
        out[f"inliers < {tau}"] = int(np.argmax(score))
    for q in (0.5, 0.8):
        out[f"quantile {q} distance"] = int(np.argmin(np.quantile(d, q, axis=1)))
    for tol in (0.95, 0.9, 0.8):  # refined pose unless its fit is worse by more than this factor
        best_ref = K + int(np.argmax(fit[K:]))
        best = int(np.argmax(fit))
        out[f"refined unless fit < {tol} x best"] = best_ref if fit[best_ref] >= tol * fit[best] else best
    return out


def report(paths: list[str]) -> None:
    for path in paths:
        with open(path, "rb") as f:
            runs = pickle.load(f)
        for name, records in runs.items():
            by_rule: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
            refined_share: dict[str, list[bool]] = defaultdict(list)
            for rec in records:
                dec = visibility_decile(rec["visib"])
                correct_all, _ = candidates(rec)
                if "free_correct" in rec:
                    correct_all = np.concatenate([correct_all, rec["free_correct"]])
                for rule, idx in criteria(rec).items():
                    by_rule[rule][dec].append(correct_all[idx])
                    refined_share[rule].append(rec["K"] <= idx < 2 * rec["K"])
            print(f"\n{path} {name}: {len(records)} targets")
            print("| rule | UAR | low-5 deciles | share refined |\n|---|---|---|---|")
            for rule, (uar, low) in uar_by_rule(by_rule).items():
                print(f"| {rule} | {uar:.3f} | {low:.3f} | {np.mean(refined_share[rule]):.2f} |")


def uar_by_rule(by_rule: dict) -> dict[str, tuple[float, float]]:
    """rule -> (UAR, mean over the five lowest deciles) of {rule: {decile: [correctness, ...]}}."""
    out = {}
    for rule, decs in by_rule.items():
        per = [float(np.mean(v)) for _, v in sorted(decs.items())]
        out[rule] = (float(np.mean(per)), float(np.mean([np.mean(decs[d]) for d in range(5) if d in decs])))
    return out


if __name__ == "__main__":
    if sys.argv[1] == "--report":
        report(sys.argv[2:])
        sys.exit(0)
    torch.set_num_threads(1)
    PRIOR_FREE = "--prior-free" in sys.argv
    sys.argv = [a for a in sys.argv if a != "--prior-free"]
    dataset_dir, per_decile, out_path = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    warn_if_test_targets(dataset_dir)
    overrides = {k: yaml.safe_load(v) for k, v in (a.split("=", 1) for a in sys.argv[4:] if "=" in a and "." in a.split("=", 1)[0])}
    runs = {}
    for spec in sys.argv[4:]:
        if "." in spec.split("=", 1)[0]:
            continue
        method, _, weights = spec.partition("=")
        runs[spec] = collect(dataset_dir, per_decile, method, weights or None, overrides, PRIOR_FREE)
        with open(out_path, "wb") as f:
            pickle.dump(runs, f)
    report([out_path])
