"""``waldo-bench score``: AR / UAR of a BOP results CSV, or COCO AP / AR with mAPD / mARD of a detections JSON.

    waldo-bench score --dataset DIR --results FILE [--out scores.json] [--preset uar|bop19|occlusion]

A ``.csv`` results file is scored as 6D poses (``tasks.scoring.recall``); a ``.json`` file as
BOP COCO-style detections (``tasks.scoring.detection``). Prints a per-decile table and writes the
scores JSON, by default next to the results file: ``<results>.scores.json`` for the default
preset ``uar``, ``<results>.<preset>.scores.json`` for the others, so scoring the same results
with another preset never replaces earlier scores. An existing scores file (default or ``--out``)
is refused unless ``--overwrite`` is given.

Which targets are scored follows the run that wrote the results: without ``--preset``,
``--split`` or ``--per-decile``, the values ``estimate`` / ``detect`` recorded in
``<results>.config.json`` are used (and logged); a flag that disagrees with them is used but
warned about, naming both. Detections whose ``.config.json`` records another dataset are
refused, as ``estimate --detections`` refuses them.

Translations are checked against the ground truth: when they are consistently 10x or 1000x off
(a CSV in centimetres or metres) a warning names the likely unit, in the log and in the scores
JSON (``warnings``). Also warned about there: an empty results file, more estimates for an
object in an image than it has instances (BOP scores only the highest-scored ones), and a
dataset whose ``waldo-bench scenes`` run did not finish.
"""

from __future__ import annotations

import argparse
import json
import logging
import operator
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["PRESET_OF_TARGETS", "register", "run", "recorded_run", "format_pose_table", "format_detection_table"]

log = logging.getLogger(__name__)

#: ``estimate --targets`` / ``detect --targets`` -> the ``--preset`` that scores the same targets
PRESET_OF_TARGETS = {"all": "uar", "bop19": "bop19", "occlusion": "occlusion"}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``score`` subcommand."""
    parser = subparsers.add_parser(
        "score",
        help="score pose results (BOP CSV) or detections (COCO JSON) on a BOP dataset",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--dataset", required=True, type=Path, help="BOP dataset root (holds models/ and the split)"
    )
    parser.add_argument("--results", required=True, type=Path, help="results CSV (poses) or detections JSON")
    parser.add_argument(
        "--out", type=Path, default=None,
        help="scores JSON (default: <results>.scores.json, or <results>.<preset>.scores.json for another preset)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing scores JSON")
    parser.add_argument(
        "--preset",
        choices=("uar", "bop19", "occlusion"),
        default=None,
        help="uar: every visible target, 0-10%% decile included; bop19: targets with visib_fract >= 0.1; "
        "occlusion: only each image's occlusion target (default: the one matching the --targets recorded in "
        "<results>.config.json, else uar)",
    )
    parser.add_argument(
        "--split", default=None, help="dataset split folder (default: the one recorded in <results>.config.json, else test)"
    )
    parser.add_argument(
        "--per-decile", type=int, default=None,
        help="score only the first N images of each requested visibility decile (the subset that "
        "`detect --per-decile N` / `estimate --per-decile N` ran on; default: the N recorded in "
        "<results>.config.json, else every image)",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(handler=run)


class ImageSubset:
    """A dataset seen through a subset of its images (``image_ids`` filtered; all else delegated)."""

    def __init__(self, dataset: Any, keep: set[tuple[int, int]]) -> None:
        self._dataset = dataset
        self._keep = keep

    def __getattr__(self, name: str) -> Any:
        return getattr(self._dataset, name)

    def scene_ids(self) -> list[int]:
        return [s for s in self._dataset.scene_ids() if any(k[0] == s for k in self._keep)]

    def image_ids(self, scene_id: int) -> list[int]:
        return [i for i in self._dataset.image_ids(scene_id) if (scene_id, i) in self._keep]

    def targets(self, preset: str = "bop19") -> list[Any]:
        return [t for t in self._dataset.targets(preset) if (t.scene_id, t.im_id) in self._keep]


def _fmt(value: float | None) -> str:
    return "   -  " if value is None else f"{value:6.3f}"


def format_pose_table(scores: dict[str, Any]) -> str:
    """Per-decile table of a pose scores dict (``PoseScores.to_json()``)."""
    lines = [
        f"{'decile':<8}{'visib':<11}{'count':>6}  {'AR_VSD':>6}  {'AR_MSSD':>7}  {'AR_MSPD':>7}  {'AR':>6}"
    ]
    for d in scores["per_decile"]:
        lo, hi = d["visib_range"]
        lines.append(
            f"{d['decile']:<8}{f'{lo:.1f}-{hi:.1f}':<11}{d['count']:>6}  {_fmt(d['ar_vsd'])}  {_fmt(d['ar_mssd']):>7}  "
            f"{_fmt(d['ar_mspd']):>7}  {_fmt(d['ar'])}"
        )
    lines.append(
        f"{'all':<8}{'':<11}{scores['n_targets']:>6}  {_fmt(scores['ar_vsd'])}  {_fmt(scores['ar_mssd']):>7}  "
        f"{_fmt(scores['ar_mspd']):>7}  {_fmt(scores['ar'])}"
    )
    n_full = 10 - len(scores["empty_deciles"])
    lines.append(
        f"AR = {scores['ar']:.4f}   UAR = {scores['uar']:.4f} (mean over {n_full} non-empty deciles; "
        f"preset {scores['preset']})"
    )
    return "\n".join(lines)


def format_detection_table(scores: dict[str, Any]) -> str:
    """Per-decile table of a detection scores dict (``tasks.scoring.detection``)."""
    counts = scores.get("gt_count_per_decile") or [None] * 10
    apd = scores.get("apd") or [None] * 10
    ard = scores.get("ard") or [None] * 10
    lines = [f"{'decile':<8}{'visib':<11}{'count':>6}  {'AP':>6}  {'AR':>6}"]
    for d in range(10):
        count = "-" if counts[d] is None else str(counts[d])
        lines.append(
            f"{d:<8}{f'{d / 10:.1f}-{(d + 1) / 10:.1f}':<11}{count:>6}  {_fmt(apd[d])}  {_fmt(ard[d])}"
        )
    lines.append(
        f"AP = {_fmt(scores.get('ap')).strip()}  AR = {_fmt(scores.get('ar')).strip()}  "
        f"mAPD = {_fmt(scores.get('mapd')).strip()}  mARD = {_fmt(scores.get('mard')).strip()}"
    )
    return "\n".join(lines)


def _is_detections_file(path: Path) -> bool:
    if path.suffix.lower() == ".json":
        return True
    if path.suffix.lower() == ".csv":
        return False
    with open(path, "rb") as fh:  # no telling suffix: a JSON file starts with [ or {
        head = fh.read(64).lstrip()
    return head[:1] in (b"[", b"{")


def default_scores_path(results: Path, preset: str) -> Path:
    """``<results>.scores.json`` for ``uar``, ``<results>.<preset>.scores.json`` for another preset."""
    suffix = ".scores.json" if preset == "uar" else f".{preset}.scores.json"
    return results.with_name(results.name + suffix)


def translation_unit_warnings(dataset: Any, rows: Sequence[Any], where: str) -> list[str]:
    """Warnings (also logged) when the rows' translations are consistently off the ground truth's
    by a unit factor: each row is compared with the nearest ground-truth instance of its object
    in its image; a median ratio |t| / |t_gt| outside [0.5, 2] names the likely unit."""
    import logging

    import numpy as np

    from tasks.scoring.pose_checks import unit_hint

    gt_cache: dict[tuple[int, int], list[Any]] = {}
    ratios = []
    for row in rows:
        key = (int(row.scene_id), int(row.im_id))
        if key not in gt_cache:
            try:
                gt_cache[key] = dataset.gt(*key, masks=False)
            except Exception:  # noqa: BLE001 - an image the dataset lacks is the scorer's to report
                gt_cache[key] = []
        norms = [float(np.linalg.norm(g.t_cam_obj_mm)) for g in gt_cache[key] if int(g.obj_id) == int(row.obj_id)]
        t = float(np.linalg.norm(row.t_cam_obj_mm))
        if norms and t > 0:
            gt_norm = min(norms, key=lambda n: abs(np.log(max(t, 1e-9) / max(n, 1e-9))))
            if gt_norm > 0:
                ratios.append(t / gt_norm)
    if len(ratios) == 0:
        return []
    ratio = float(np.median(ratios))
    if 0.5 <= ratio <= 2.0:
        return []
    message = (
        f"{where}: the translations are {ratio:.3g}x the ground truth's distance (median over {len(ratios)} rows): "
        f"{unit_hint(ratio)}; BOP results are in mm"
    )
    logging.getLogger(__name__).warning(message)
    return [message]


def recorded_run(results: Path) -> tuple[dict[str, Any], Path | None]:
    """The settings that ``estimate`` / ``detect`` recorded beside ``results`` in
    ``<results>.config.json`` (``detect`` keeps ``per_decile`` and ``limit`` under ``settings``),
    and that file; ({}, None) without it."""
    from tasks.errors import ResultsFormatError

    sidecar = Path(str(results) + ".config.json")
    if not sidecar.is_file():
        return {}, None
    try:
        meta = json.loads(sidecar.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ResultsFormatError(
            f"{sidecar}: not valid JSON ({exc}); rerun the command that wrote {results}, or move the file away"
        ) from None
    if not isinstance(meta, dict):
        raise ResultsFormatError(f"{sidecar}: top level is {type(meta).__name__}; expected the run's settings object")
    nested = meta.get("settings")
    return ({**nested, **meta} if isinstance(nested, dict) else meta), sidecar


def _setting(
    flag: str, given: Any, recorded: Any, default: Any, sidecar: Path | None, warnings: list[str],
    agrees: Callable[[Any, Any], bool] = operator.eq,
) -> Any:
    """``given`` when passed (warning when it disagrees with the recorded value), else the value
    recorded by the run that wrote the results, else ``default``."""
    if recorded is None:
        return default if given is None else given
    if given is None:
        log.info("%s %s, as recorded in %s by the run that wrote the results", flag, recorded, sidecar)
        return recorded
    if not agrees(given, recorded):
        message = (
            f"{flag} {given} differs from {flag} {recorded} recorded in {sidecar} by the run that wrote the results: "
            f"the scores cover other targets than those it estimated; leave {flag} out to use {recorded}"
        )
        log.warning("%s", message)
        warnings.append(message)
    return given


def _resolve_settings(args: argparse.Namespace, warnings: list[str]) -> tuple[str, str, int | None, Path | None]:
    """(preset, split, per_decile) from the flags, else from ``<results>.config.json``, and that file."""
    from tasks.errors import ResultsFormatError

    recorded, sidecar = recorded_run(args.results)
    per_decile = recorded.get("per_decile")
    if per_decile is not None and not (type(per_decile) is int and per_decile >= 1):
        raise ResultsFormatError(f"{sidecar}: per_decile is {per_decile!r}; expected a number of images >= 1 or null")
    split = recorded.get("split")
    preset = PRESET_OF_TARGETS.get(str(recorded.get("targets")))
    resolved = (
        # every target estimated ("all") makes any preset a subset of them
        _setting("--preset", args.preset, preset, "uar", sidecar, warnings, lambda g, r: r in (g, "uar")),
        _setting("--split", args.split, split if isinstance(split, str) else None, "test", sidecar, warnings),
        _setting("--per-decile", args.per_decile, per_decile, None, sidecar, warnings),
        sidecar,
    )
    limit = recorded.get("limit")
    if limit is not None:
        message = (
            f"{sidecar}: the run that wrote {args.results} stopped after its first {limit} images (--limit {limit}): "
            "the targets of the other images count as misses; rerun it with --per-decile N for a balanced subset"
        )
        log.warning("%s", message)
        warnings.append(message)
    return resolved


def _check_out_folder(out: Path) -> None:
    # check_output_path accepts a folder still to be made (estimate makes it); scores are written
    # into an existing one, so a missing folder is named now, not after the scoring.
    from tasks.errors import TasksError

    if not out.parent.is_dir():
        raise TasksError(f"--out {out}: the folder {out.parent} does not exist; create it or choose another path")


def _dataset_warnings(dataset: Any) -> list[str]:
    """A half-written dataset (an interrupted ``waldo-bench scenes``) is scored as it stands, but said."""
    unwritten = dataset.unwritten_images()
    if unwritten is None:
        return []
    missing, planned = unwritten
    message = (
        f"{dataset.root}: {missing} of the {planned} images planned in generation_config.json are missing "
        f"(an interrupted `waldo-bench scenes`); the scores cover the {planned - missing} written images only: "
        "resume the dataset by rerunning the same `waldo-bench scenes` command"
    )
    log.warning("%s", message)
    return [message]


def _check_cameras(dataset: Any) -> None:
    """Every scored image's cam_K and depth_scale (the reader checks them), and the first image's
    depth against its ground truth per scene (VSD reads the depth: a wrong depth_scale would skew it)."""
    for scene_id in dataset.scene_ids():
        image_ids = dataset.image_ids(scene_id)
        for im_id in image_ids:
            dataset.camera(scene_id, im_id)
        if image_ids:
            dataset.check_depth_scale(scene_id, image_ids[0])


def run(args: argparse.Namespace) -> int:
    """Handler of ``waldo-bench score``; returns the exit code."""
    from sim_scenes.bop import BopDataset
    from tasks.errors import ResultsFormatError, TasksError
    from tasks.scoring.results_io import read_results_csv, write_scores_json
    from tasks.sweep.outputs import check_output_path

    if args.results.is_dir():
        raise ResultsFormatError(
            f"--results {args.results} is a directory; expected a results CSV (poses) or detections JSON file"
        )
    if not args.results.is_file():
        raise ResultsFormatError(f"{args.results}: results file does not exist")
    if args.per_decile is not None and args.per_decile < 1:
        raise TasksError(f"--per-decile {args.per_decile}: expected a number of images >= 1")
    warnings: list[str] = []
    preset, split, per_decile, sidecar = _resolve_settings(args, warnings)
    out = args.out if args.out is not None else default_scores_path(args.results, preset)
    check_output_path(out, args.overwrite)
    _check_out_folder(out)
    full: Any = BopDataset(args.dataset, split=split)
    warnings += _dataset_warnings(full)
    dataset = full
    if per_decile is not None:
        from tasks.evaluation.estimate import images_per_decile

        dataset = ImageSubset(full, images_per_decile(full, per_decile) or set())
    settings: dict[str, Any] = {
        "dataset": str(args.dataset),
        "split": split,
        "results": str(args.results),
        "preset": preset,
        "per_decile": per_decile,
        "recorded_settings": None if sidecar is None else str(sidecar),
    }
    start = time.perf_counter()
    if _is_detections_file(args.results):
        try:
            from tasks.scoring import detection
        except ModuleNotFoundError as exc:
            raise ResultsFormatError(
                f"{args.results}: detections need tasks.scoring.detection, which is not installed ({exc})"
            ) from None
        detection.check_detections_dataset(args.results, full, what="--results")  # the whole dataset's fingerprint
        scores = detection.score_detections(
            dataset,
            args.results,
            min_visib_fract=0.1 if preset == "bop19" else 0.0,
            progress=not args.no_progress,
        )
        table = format_detection_table(scores)
    else:
        from tasks.scoring.recall import score_dataset

        full.check_models_info()  # before the CSV is blamed for an object models_info.json lacks
        rows = read_results_csv(args.results, known_obj_ids=dataset.models_info)
        if not rows:
            message = f"0 estimates in {args.results}: every target is scored as a miss; check that the estimator wrote its rows"
            log.warning("%s", message)
            warnings.append(message)
        _check_cameras(dataset)
        pose_scores = score_dataset(dataset, rows, preset=preset, progress=not args.no_progress)
        # the units check sees what is scored: rows the top-N rule ignored must not sway it
        warnings += translation_unit_warnings(dataset, pose_scores.evaluated, str(args.results))
        scores = pose_scores.to_json()  # holds the scorer's own warnings (estimates the top-N rule ignored)
        table = format_pose_table(scores)
    if warnings:
        scores["warnings"] = [*scores.get("warnings", []), *warnings]
    settings["seconds"] = round(time.perf_counter() - start, 3)
    write_scores_json(out, scores, extra={"run": settings})
    print(table)
    print(f"scores written to {out}")
    return 0
