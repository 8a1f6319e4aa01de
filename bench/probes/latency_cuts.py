"""Latency cuts of the ``waldo`` preset, each paired against it on validation targets and timed
against ``sam6d`` in the same run.

Reproduces the evaluation behind ``pipeline.dense_keep_within`` and ``pipeline.prior_stop_above``
(waldo.config; docs/design-decisions.md, "Latency cuts of waldo, paired on validation"). Every
candidate is a preset (shipped weights) with ``PipelineConfig`` fields replaced, scored as
``bench.probes.val_tuning`` scores (BOP19 errors, ``occlusion`` targets, UAR per decile; the probe
refuses a dataset whose targets include test-split objects). All candidates run on each instance
in turn, the first to run rotating, so the load of a shared machine falls alike on all of them.
Printed per candidate: UAR overall and over the five lowest deciles, the paired difference to
``waldo`` on the same instances with its 95 % stratified bootstrap interval
(``tasks.sweep.summary.paired_difference``), the median instance latency (template preparation
excluded) and its ratio to ``sam6d``'s median from the same run, and the mean number of prior runs.

``--simulate`` adds the prior's early stop (``prior_stop_above``) at each threshold, computed
offline: stopping after run r gives exactly what ``prior_runs = r + 1`` gives (run r's RANSAC seed
does not depend on the others, and nothing after the prior draws differently), so the
``prior_runs=1`` / ``=2`` / ``waldo`` (3 runs) results and the ICP scores of each instance's runs
decide every instance's outcome. A real run of ``prior_stop_above=X`` is compared with its
simulation in the "check" column (instances whose correctness differs).

Decision rule, fixed before the run: the ``waldo`` preset changes only if a candidate's paired
UAR difference has a 95 % interval containing 0 or above it with its lower bound above -0.01,
and the candidate lowers waldo's median latency. Candidates are chosen on ``runs/val_tune`` and
the choice is confirmed on ``runs/val_lat`` (fresh scenes of the same validation objects).

Run (each candidate costs about 1.5 CPU-minutes per 200 targets)::

    waldo-bench scenes --split val --out runs/val_tune --deciles all --count 20 --seed 4242
    waldo-bench scenes --split val --out runs/val_lat --deciles all --count 20 --seed 5151
    nice -n 10 python -m bench.probes.latency_cuts --dataset runs/val_tune --simulate 0.7,0.8 \
        --candidates sam6d,waldo,prior_runs=1,prior_runs=2,hypotheses=2,dense_keep_within=0.5,dense_keep_within=0.8,dense_keep_within=0.9
    nice -n 10 python -m bench.probes.latency_cuts --dataset runs/val_lat \
        --candidates sam6d,waldo,dense_keep_within=0.5,dense_keep_within=0.9

Results are kept in ``--out`` (default ``<dataset>/latency_cuts.json``), and a rerun without
``--candidates`` only prints them. The candidate ``waldo`` is the preset with every hypothesis
refined (``dense_keep_within=0``), the baseline the preset's 0.9 was chosen against. The
``runs/val_tune`` figures in waldo.config were measured with a 3-run prior, the ``runs/val_lat``
ones with the presets' 5 runs; a rerun today pairs every candidate on 5 runs.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.probes.val_tuning import SEED, _uar, compare
from tasks.errors import TasksError
from tasks.sweep.summary import paired_difference

#: the two presets; any other candidate is ``[PRESET:]FIELD=VALUE[+FIELD=VALUE]`` of
#: ``waldo.config.PipelineConfig``, or ``SECTION.FIELD=VALUE`` of another section (preset ``waldo``
#: when none is named), e.g. ``prior_runs=2`` or ``dense_keep_within=0.9+matcher.dense_points=256``
#: (``waldo`` refines every hypothesis: the baseline the preset's ``dense_keep_within`` was chosen against)
CANDIDATES: dict[str, tuple[str, dict[str, Any]]] = {"sam6d": ("sam6d", {}), "waldo": ("waldo", {"pipeline.dense_keep_within": 0.0})}
BASELINE = "waldo"


def candidate(name: str) -> tuple[str, dict[str, Any]]:
    """The preset and dotted overrides of a candidate name (``CANDIDATES``, or ``[PRESET:]FIELD=VALUE``
    with several ``FIELD=VALUE`` joined by ``+``)."""
    import yaml

    if name in CANDIDATES:
        return CANDIDATES[name]
    method, _, rest = name.rpartition(":")
    overrides = {}
    for item in rest.split("+"):
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise TasksError(f"candidate {name!r}: expected sam6d, waldo or [PRESET:]FIELD=VALUE[+FIELD=VALUE]")
        # a bare field is the pipeline's; a dotted one names its section (matcher.dense_points)
        overrides[key if "." in key else f"pipeline.{key}"] = yaml.safe_load(value)
    return (method or "waldo"), overrides


class Interleaved:
    """Every estimator of ``estimators`` on each instance in turn, the first to run rotating from
    one instance to the next, so that the load of a shared machine falls alike on all of them.
    Keeps each one's result and time (template preparation excluded) and, for those that register,
    the ICP scores of the prior's runs, all keyed ``scene/im/obj``; returns the first's result."""

    def __init__(self, estimators: dict[str, Any]) -> None:
        self.estimators = estimators
        self.name = next(iter(estimators))
        self.results: dict[str, dict[str, Any]] = {n: {} for n in estimators}
        self.times: dict[str, dict[str, float]] = {n: {} for n in estimators}
        self.prior_runs: dict[str, dict[str, list[float]]] = {n: {} for n in estimators}
        self._calls = 0
        self._current = ("", "")

    def estimate(self, observation: Any, model: Any) -> Any:
        key = f"{observation.scene_id}/{observation.im_id}/{observation.obj_id}"
        names = list(self.estimators)
        shift = self._calls % len(names)
        self._calls += 1
        for name in names[shift:] + names[:shift]:
            self._current = (name, key)
            t0 = time.perf_counter()
            result = self.estimators[name].estimate(observation, model)
            elapsed = time.perf_counter() - t0
            if isinstance(result, list) and result:  # one-off per object, reported apart
                elapsed -= result[0].timings_s.get("model_preparation", 0.0)
            self.results[name][key], self.times[name][key] = result, elapsed
        return self.results[names[0]][key]

    @contextlib.contextmanager
    def recording(self) -> Iterator[None]:
        """``waldo.matching.observation_registrations`` wrapped for the block, recording the runs' scores."""
        import waldo.matching as matching

        original = matching.observation_registrations

        def registrations(obs: Any, model: Any, config: Any, rng: Any, overlap: bool = True) -> Any:
            runs = original(obs, model, config, rng, overlap)
            if runs is not None:
                name, key = self._current
                self.prior_runs[name][key] = [float(r.fitness) for r in runs]
            return runs

        matching.observation_registrations = registrations
        try:
            yield
        finally:
            matching.observation_registrations = original


def run_candidates(dataset_dir: Path, names: Sequence[str], out: Path, per_decile: int | None = None) -> dict[str, Any]:
    """Evaluate ``names`` interleaved per instance (one batch: their latencies compare) and store them
    in ``out``; ``per_decile``: only the first images of each decile (a smoke run)."""
    from sim_scenes.bop import BopDataset
    from tasks.evaluation.estimate import estimate_dataset, images_per_decile
    from tasks.evaluation.splits import targets_in_test_split
    from tasks.scoring import score_poses
    from tasks.scoring.recall import ScoredPose, dataset_images, load_scoring_models
    from waldo.config import preset
    from waldo.pipeline import WaldoEstimator

    found = targets_in_test_split(dataset_dir)
    if found:
        raise TasksError(f"{dataset_dir}'s targets include test-split objects ({', '.join(found)}); use a validation dataset")
    results: dict[str, Any] = json.loads(out.read_text()) if out.is_file() else {}
    batch = time.strftime("%Y-%m-%dT%H:%M:%S")
    built = {name: candidate(name) for name in names}
    inter = Interleaved({name: WaldoEstimator(preset(m).replace(**o), seed=SEED) for name, (m, o) in built.items()})
    dataset = BopDataset(dataset_dir)
    only = images_per_decile(dataset, per_decile)
    with inter.recording():
        estimate_dataset(dataset, inter, targets="occlusion", seed=SEED, only_images=only, progress=sys.stderr.isatty(), desc="interleaved")
    images = [im for im in dataset_images(dataset, "occlusion") if only is None or (im.scene_id, im.im_id) in only]
    models = load_scoring_models(dataset, {g.obj_id for im in images for g in im.gts})
    for name, (method, overrides) in built.items():
        rows = []
        for key, res in inter.results[name].items():
            if isinstance(res, list) and res:
                scene_id, im_id, obj_id = (int(v) for v in key.split("/"))
                rows.append(ScoredPose(scene_id, im_id, obj_id, float(res[0].score), res[0].R_cam_obj, res[0].t_cam_obj_mm))
        scores = score_poses(images, rows, models, preset="occlusion")
        results[name] = {
            "method": method, "overrides": overrides, "batch": batch, "prior_runs": inter.prior_runs[name],
            "uar": scores.uar,
            "instances": {f"{i.scene_id}/{i.im_id}/{i.gt_id}": [i.decile, i.correctness] for i in scores.instances},
            "median_instance_s": float(np.median(list(inter.times[name].values()))),
            "times_s": inter.times[name],
        }
    out.write_text(json.dumps(results))
    return results


def _obj_of(dataset_dir: Path) -> dict[str, str]:
    """``scene/im/gt`` instance keys -> ``scene/im/obj`` prior-run keys (from the scene ground truth)."""
    from sim_scenes.bop import BopDataset
    from tasks.scoring.recall import dataset_images

    out = {}
    for im in dataset_images(BopDataset(dataset_dir), "occlusion"):
        for gt_id, g in enumerate(im.gts):  # the list index is the gt_id
            out[f"{im.scene_id}/{im.im_id}/{gt_id}"] = f"{im.scene_id}/{im.im_id}/{g.obj_id}"
    return out


def simulate(results: dict[str, Any], thresholds: Sequence[float], dataset_dir: Path) -> dict[str, Any]:
    """``prior_stop_above=T`` per threshold from the 1-, 2- and 3-run results (see the module
    docstring): instances keyed as ``evaluate``'s, with the mean number of runs made."""
    by_runs = {1: results["prior_runs=1"]["instances"], 2: results["prior_runs=2"]["instances"], 3: results[BASELINE]["instances"]}
    scores = results[BASELINE]["prior_runs"]
    obj_of = _obj_of(dataset_dir)
    out = {}
    for thr in thresholds:
        inst, made = {}, []
        for key, (decile, correct) in by_runs[3].items():
            runs = scores.get(obj_of.get(key, ""), [])
            n = next((i + 1 for i, s in enumerate(runs) if s > thr), len(runs)) if runs else 3
            n = min(max(n, 1), 3)
            made.append(n if runs else 0)
            if key in by_runs[n]:
                inst[key] = [decile, by_runs[n][key][1]]
            else:
                inst[key] = [decile, correct]
        out[f"sim prior_stop_above={thr:g}"] = {"instances": inst, "median_instance_s": None, "mean_runs": float(np.mean(made))}
    return out


def table(results: dict[str, Any], sims: dict[str, Any]) -> str:
    """The markdown table of every stored candidate and simulation against ``waldo``."""
    allres = {**results, **sims}
    names = [BASELINE] + [n for n in allres if n != BASELINE]
    rows = compare(allres, names)
    sam6d = {r["batch"]: r["median_instance_s"] for n, r in results.items() if n == "sam6d"}

    def interval(d: dict[str, Any]) -> str:
        lo, hi = d["ci95"]
        return f"{d['diff']:+.3f} [{lo:+.3f}, {hi:+.3f}]"

    lines = [f"paired against `{BASELINE}` on {rows[0]['n']} validation targets", "",
             "| candidate | UAR | UAR low-5 | dUAR [95 % CI] | dUAR low-5 [95 % CI] | median s | / sam6d | mean runs | check |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        res = allres[r["candidate"]]
        med = res.get("median_instance_s")
        ref = sam6d.get(res.get("batch"))
        ratio = f"{med / ref:.2f}" if med and ref else "-"
        runs = res.get("prior_runs")
        mean_runs = res.get("mean_runs") or (float(np.mean([len(v) for v in runs.values()])) if runs else None)
        check = "-"
        sim = sims.get("sim " + r["candidate"].split(":")[-1]) if r["candidate"].startswith("prior_stop_above") else None
        if sim is not None:
            check = str(sum(1 for k, v in res["instances"].items() if k in sim["instances"] and sim["instances"][k][1] != v[1]))
        lines.append(
            f"| {r['candidate']} | {r['uar']:.3f} | {r['uar_low5']:.3f} | {interval(r['diff'])} | {interval(r['diff_low5'])} | "
            f"{f'{med:.3f}' if med else '-'} | {ratio} | {f'{mean_runs:.2f}' if mean_runs else '-'} | {check} |"
        )
    return "\n".join(lines)


def paired(results: dict[str, Any], a: str, b: str) -> dict[str, Any]:
    """The paired UAR difference of candidate ``a`` against ``b`` (both stored) on their shared instances."""
    ia, ib = results[a]["instances"], results[b]["instances"]
    keys = sorted(set(ia) & set(ib))
    dec = [ia[k][0] for k in keys]
    d = paired_difference([ia[k][1] for k in keys], [ib[k][1] for k in keys], dec, seed=SEED)
    return {**d, "uar_a": _uar([ia[k][1] for k in keys], dec), "uar_b": _uar([ib[k][1] for k in keys], dec)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True, help="validation BOP dataset (waldo-bench scenes --split val)")
    parser.add_argument("--candidates", default="", help="comma-separated candidate names to evaluate now (sam6d first)")
    parser.add_argument("--simulate", default="", help="comma-separated prior_stop_above thresholds to compute offline")
    parser.add_argument("--per-decile", type=int, help="only the first N images of each decile (a smoke run)")
    parser.add_argument("--out", type=Path, help="per-instance results (default <dataset>/latency_cuts.json)")
    args = parser.parse_args(argv)
    out = args.out or args.dataset / "latency_cuts.json"
    names = [n for n in args.candidates.split(",") if n]
    results = run_candidates(args.dataset, names, out, args.per_decile) if names else json.loads(out.read_text())
    thresholds = [float(v) for v in args.simulate.split(",") if v]
    sims = simulate(results, thresholds, args.dataset) if thresholds else {}
    print(table(results, sims))
    return 0


if __name__ == "__main__":
    sys.exit(main())
