"""Validation tuning of the ``fpfh-icp`` baseline's settings and of the presets' registration prior.

Reproduces the choice of ``waldo.baselines.fpfh_icp.FpfhIcpSettings``' defaults and of the prior
recipe both presets run (``waldo.config``: ``prior_runs``, ``prior_registration``, ``prior_normals``,
``prior_normal_radius``; docs/design-decisions.md, "Validation tuning of fpfh-icp and the prior").
Every candidate changes one knob of the current default and is evaluated on the same validation
targets (obj_ids 301-309; the probe refuses a dataset whose targets include test-split objects),
scored as ``waldo-bench ablate`` scores (BOP19 errors, ``occlusion`` targets, UAR per decile).
Printed per candidate: UAR over all ten deciles and over the five lowest (0-50 % visible), and the
paired difference to the default on the same instances with its 95 % stratified bootstrap
interval (``tasks.sweep.summary.paired_difference``, instances resampled within their decile).

Decision rule, fixed before the run: a candidate replaces the default only if its paired UAR
difference (all deciles) has a 95 % interval above 0; otherwise the default stays.

Run (about 1 minute per fpfh-icp candidate and 2-3 minutes per waldo candidate on 2 cores for 200
targets)::

    waldo-bench scenes --split val --out runs/val_tune --deciles all --count 20 --seed 4242
    nice -n 10 python -m bench.probes.val_tuning --dataset runs/val_tune --grid fpfh-icp
    nice -n 10 python -m bench.probes.val_tuning --dataset runs/val_tune --grid prior
    nice -n 10 python -m bench.probes.val_tuning --dataset runs/val_tune --grid tokens
    nice -n 10 python -m bench.probes.val_tuning --dataset runs/val_tune --grid fit-tokens [--masks noisy]

Each candidate's per-instance scores are kept in ``--out`` (default
``<dataset>/val_tuning_<grid>.json``), so an interrupted run resumes and a rerun only prints.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tasks.errors import TasksError
from tasks.sweep.summary import paired_difference

#: the five lowest visibility deciles: targets 0-50 % visible
LOW_DECILES = range(5)
SEED = 0

#: the settings the tuning started from (FpfhIcpSettings before it: 5 hypotheses); every
#: candidate is these with one knob changed, so the probe reproduces the tuning whatever the
#: defaults are now (8 hypotheses, the tuning's outcome)
FPFH_ICP_START: dict[str, Any] = {"n_hypotheses": 5}

#: one knob at a time around the starting settings (voxel 0.05, radius 8 voxels, 5 hypotheses,
#: ICP at 3 then 1 voxels); the first entry is the starting point
FPFH_ICP_GRID: tuple[tuple[str, dict[str, Any]], ...] = (
    ("default", {}),
    ("voxel_frac=0.04", {"voxel_frac": 0.04}),
    ("voxel_frac=0.065", {"voxel_frac": 0.065}),
    ("feature_radius_vox=6", {"feature_radius_vox": 6.0}),
    ("feature_radius_vox=10", {"feature_radius_vox": 10.0}),
    ("n_hypotheses=3", {"n_hypotheses": 3}),
    ("n_hypotheses=8", {"n_hypotheses": 8}),
    ("icp_distances_vox=(2,1)", {"icp_distances_vox": (2.0, 1.0)}),
    ("icp_distances_vox=(4,1.5)", {"icp_distances_vox": (4.0, 1.5)}),
)

#: the prior the tuning started from (the presets before it: 3 runs); as for fpfh-icp, every
#: candidate is these with one knob changed (the presets now run 5, the tuning's outcome)
PRIOR_START: dict[str, Any] = {"pipeline.prior_runs": 3}

#: one knob at a time around the presets' prior (3 fpfh-icp runs on the depth map's normals),
#: run by the ``waldo`` preset with its shipped weights; the first entry is the starting point
PRIOR_GRID: tuple[tuple[str, dict[str, Any]], ...] = (
    ("default", {}),
    ("prior_runs=1", {"pipeline.prior_runs": 1}),
    ("prior_runs=5", {"pipeline.prior_runs": 5}),
    ("prior_registration=compact", {"pipeline.prior_registration": "compact"}),
    ("prior_normals=pca r=0.15", {"pipeline.prior_normals": "pca", "pipeline.prior_normal_radius": 0.15}),
    ("prior_normals=pca r=0.25", {"pipeline.prior_normals": "pca", "pipeline.prior_normal_radius": 0.25}),
)

#: the occlusion tokens in the depth check (``pipeline.consistency_tokens``), from the waldo preset
#: as it is (0: occluded points neutral)
TOKENS_GRID: tuple[tuple[str, dict[str, Any]], ...] = (
    ("default", {}),
    ("consistency_tokens=0.5", {"pipeline.consistency_tokens": 0.5}),
    ("consistency_tokens=1", {"pipeline.consistency_tokens": 1.0}),
)

#: the background tokens in Eq. 3 of the fit score (``pipeline.fit_token_weights``), from the waldo
#: preset as it is (0: every observed point alike); run with ``--masks noisy`` too, where they matter
FIT_TOKENS_GRID: tuple[tuple[str, dict[str, Any]], ...] = (
    ("default", {}),
    ("fit_token_weights=0.5", {"pipeline.fit_token_weights": 0.5}),
    ("fit_token_weights=1", {"pipeline.fit_token_weights": 1.0}),
)

#: grid name -> (method, the settings its candidates start from, the candidates)
GRIDS: dict[str, tuple[str, dict[str, Any], tuple[tuple[str, dict[str, Any]], ...]]] = {
    "fpfh-icp": ("fpfh-icp", FPFH_ICP_START, FPFH_ICP_GRID),
    "prior": ("waldo", PRIOR_START, PRIOR_GRID),
    "tokens": ("waldo", {}, TOKENS_GRID),
    "fit-tokens": ("waldo", {}, FIT_TOKENS_GRID),
}
#: the mask noise severity of ``--masks noisy`` (``waldo.mask_noise.corrupt_mask``, the sensor tracks' level)
NOISY_MASK_LEVEL = 0.5


def build_candidate(method: str, overrides: dict[str, Any], start: dict[str, Any] | None = None) -> Any:
    """The estimator of one candidate: ``fpfh-icp`` with ``FpfhIcpSettings`` fields replaced, or a
    preset (shipped weights) with dotted config fields replaced, both from ``start`` (default: the
    grid's start, ``FPFH_ICP_START`` / ``PRIOR_START``)."""
    if method == "fpfh-icp":
        from waldo.baselines.fpfh_icp import FpfhIcpEstimator, FpfhIcpSettings

        base = FPFH_ICP_START if start is None else start
        return FpfhIcpEstimator(dataclasses.replace(FpfhIcpSettings(seed=SEED), **{**base, **overrides}))
    from waldo.config import preset
    from waldo.pipeline import WaldoEstimator

    base = PRIOR_START if start is None else start
    return WaldoEstimator(preset(method).replace(**{**base, **overrides}), seed=SEED)


def evaluate(dataset_dir: Path, estimator: Any, desc: str, masks: str = "gt") -> dict[str, Any]:
    """Per-instance correctness (share of BOP thresholds passed) and decile of every occlusion
    target, keyed ``scene/image/gt``, with the candidate's UAR as ``waldo-bench ablate`` reports it.
    masks: "gt" or "noisy" (each target's mask corrupted at ``NOISY_MASK_LEVEL``, the same for
    every candidate)."""
    from sim_scenes.bop import BopDataset
    from tasks.evaluation.estimate import estimate_dataset
    from tasks.scoring import score_poses
    from tasks.scoring.recall import dataset_images, load_scoring_models

    dataset = BopDataset(dataset_dir)
    images = dataset_images(dataset, "occlusion")
    models = load_scoring_models(dataset, {g.obj_id for im in images for g in im.gts})
    run = estimate_dataset(
        dataset, estimator, targets="occlusion", masks=masks, noise_level=NOISY_MASK_LEVEL, seed=SEED,
        progress=sys.stderr.isatty(), desc=desc,
    )
    scores = score_poses(images, run.rows, models, preset="occlusion")
    return {
        "uar": scores.uar,
        "instances": {f"{i.scene_id}/{i.im_id}/{i.gt_id}": [i.decile, i.correctness] for i in scores.instances},
        "median_instance_s": float(np.median(run.instance_times_s)) if run.instance_times_s else None,
    }


def _uar(values: Sequence[float], deciles: Sequence[int]) -> float:
    v, d = np.asarray(values), np.asarray(deciles)
    return float(np.mean([v[d == k].mean() for k in np.unique(d)]))


def compare(results: dict[str, dict[str, Any]], names: Sequence[str]) -> list[dict[str, Any]]:
    """Each candidate against ``names[0]`` (the default) on the instances both scored: UAR overall
    and over the five lowest deciles, paired differences with 95 % stratified bootstrap intervals."""
    base = results[names[0]]["instances"]
    rows = []
    for name in names:
        inst = results[name]["instances"]
        keys = sorted(set(base) & set(inst))
        dec = [inst[k][0] for k in keys]
        a, b = [inst[k][1] for k in keys], [base[k][1] for k in keys]
        low = [i for i, d in enumerate(dec) if d in LOW_DECILES]
        rows.append({
            "candidate": name,
            "n": len(keys),
            "uar": _uar(a, dec),
            "uar_low5": _uar([a[i] for i in low], [dec[i] for i in low]),
            "diff": paired_difference(a, b, dec, seed=SEED),
            "diff_low5": paired_difference([a[i] for i in low], [b[i] for i in low], [dec[i] for i in low], seed=SEED),
            "median_instance_s": results[name]["median_instance_s"],
        })
    return rows


def markdown(rows: Sequence[dict[str, Any]], grid: str) -> str:
    def interval(d: dict[str, Any]) -> str:
        lo, hi = d["ci95"]
        return f"{d['diff']:+.3f} [{lo:+.3f}, {hi:+.3f}]"

    lines = [f"{grid}: paired against `{rows[0]['candidate']}` on {rows[0]['n']} validation targets", "",
             "| candidate | UAR | UAR low-5 | dUAR [95 % CI] | dUAR low-5 [95 % CI] | median s |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['candidate']} | {r['uar']:.3f} | {r['uar_low5']:.3f} | {interval(r['diff'])} | "
                     f"{interval(r['diff_low5'])} | {r['median_instance_s']:.2f} |")
    return "\n".join(lines)


def run_grid(
    dataset_dir: Path, grid: str, out: Path, build: Callable[[str, dict[str, Any], dict[str, Any]], Any] = build_candidate,
    masks: str = "gt",
) -> str:
    """Evaluate every candidate of ``grid`` not yet in ``out`` (storing it there) and return the table;
    ``masks``: ``evaluate``'s."""
    from tasks.evaluation.splits import targets_in_test_split

    found = targets_in_test_split(dataset_dir)
    if found:
        raise TasksError(
            f"{dataset_dir}'s targets include test-split objects ({', '.join(found)}); tune on a validation "
            "dataset: waldo-bench scenes --split val --out runs/val_tune --deciles all --count 20 --seed 4242"
        )
    method, start, candidates = GRIDS[grid]
    results: dict[str, Any] = json.loads(out.read_text()) if out.is_file() else {}
    for name, overrides in candidates:
        if name in results and results[name].get("overrides") == _jsonable(overrides):
            continue
        estimator = build(method, overrides, start)
        results[name] = {"overrides": _jsonable(overrides), **evaluate(dataset_dir, estimator, f"{grid} {name}", masks)}
        out.write_text(json.dumps(results))  # after every candidate, so an interrupted run resumes
    return markdown(compare(results, [name for name, _ in candidates]), grid)


def _jsonable(overrides: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(overrides))  # tuples as lists, as read back from the file


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True, help="validation BOP dataset (waldo-bench scenes --split val)")
    parser.add_argument("--grid", choices=sorted(GRIDS), required=True)
    parser.add_argument("--masks", choices=("gt", "noisy"), default="gt",
                        help=f"ground-truth masks, or each corrupted at severity {NOISY_MASK_LEVEL} (default gt)")
    parser.add_argument("--out", type=Path, help="per-instance results (default <dataset>/val_tuning_<grid>[_noisy].json)")
    args = parser.parse_args(argv)
    suffix = "" if args.masks == "gt" else f"_{args.masks}"
    print(run_grid(args.dataset, args.grid, args.out or args.dataset / f"val_tuning_{args.grid}{suffix}.json", masks=args.masks))
    return 0


if __name__ == "__main__":
    sys.exit(main())
