"""The sweep driver: validate, claim the folder, plan, run the missing work on an executor, append
each record to the crash-safe store as it arrives, then summarise and write tables, plots and
the rerun recording. Only this driver writes the store, whichever executor (``tasks.sweep.executors``:
this machine's processes, or Ray actors) runs the work.

Before any work the driver checks what it will write: the folder and its records file must be
writable, and it holds an exclusive lock (``fcntl.flock`` on ``sweep.lock`` in the folder, with
the holder's pid) for the whole run, so a second sweep into the same folder stops at once instead
of computing and appending every record again. The lock dies with its process: a stale
``sweep.lock`` of a killed run never blocks."""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import functools
import json
import logging
import os
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tqdm import tqdm

from tasks.errors import TasksError
from tasks.sweep.config import ORACLE, SweepConfig
from tasks.sweep.executors import capped_workers, make_executor
from tasks.sweep.plan import default_pool, plan_instances, sensor_cells, sweep_library, work_items
from tasks.sweep.records import RecordStore, sweep_records, write_json_atomic
from tasks.sweep.summary import summarize_records
from tasks.sweep.warmup import warm_object_caches
from tasks.sweep.worker import WORKER_MEMORY_GB, InstanceRunner, grasp_planner

__all__ = ["run_sweep", "validate_sweep", "recorder_close", "LOCK_NAME"]

logger = logging.getLogger(__name__)

#: The lock file a running sweep holds in its folder.
LOCK_NAME = "sweep.lock"
#: The outputs a resumed run appends to or replaces (plots aside): each must accept writes.
_WRITTEN = ("records.jsonl", "sweep_config.json", "summary.json", "results.md")


def _check_writable(out: Path) -> None:
    """Refuse, before any work, a folder whose outputs could not be written: ``out`` (or the
    nearest existing folder above it, when it is new) takes a probe file, and each existing output
    opens for appending (nothing is changed). Finding this after the scenes ran loses them."""
    blocker = next((p for p in (out, *out.parents) if p.exists()), Path("."))
    if not blocker.is_dir():
        where = "is a file" if blocker == out else f"lies under {blocker}, which is a file"
        raise TasksError(f"--out {out} {where}; a sweep writes a folder: choose another --out")
    fix = "(chmod u+w; chattr -i if immutable) or choose another --out"
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-probe-", dir=blocker)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise TasksError(f"--out {out}: cannot create files in {blocker} ({exc.strerror or exc}); make it writable {fix}") from exc
    for name in _WRITTEN:
        path = out / name
        if not os.path.lexists(path):
            continue
        try:
            with open(path, "ab"):
                pass
        except OSError as exc:
            raise TasksError(f"{path} cannot be written ({exc.strerror or exc}); the sweep appends to or replaces it: make it a writable file {fix}") from exc


@contextlib.contextmanager
def _folder_lock(out: Path) -> Iterator[None]:
    """Hold ``out/sweep.lock`` exclusively for the run; another holder -> TasksError naming its pid."""
    fh = open(out / LOCK_NAME, "a+", encoding="utf-8")  # noqa: SIM115 - held open for the run
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            raise TasksError(
                f"another sweep is writing {out} (pid {holder}); wait for it to end, or choose another --out"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        yield
    finally:
        fh.close()  # releases the lock; the file stays (removing it would race a starting run)


def _check_scene_sizes(config: SweepConfig, library: Any) -> None:
    """The largest clutter level must fit the library, as ``scenes`` demands of each scene; a
    sweep would otherwise record every scene as ``no_scene`` and end with empty tables."""
    from sim_scenes.scene import SceneConfig

    most = max(config.distractors)
    occluders = 0 if config.natural else SceneConfig.occluders  # occluders only for a requested band
    others = len(library.names()) - 1  # every object but the target
    if most + occluders > others:
        raise TasksError(
            f"distractors {most}: a scene needs {most + occluders} objects besides the target (distractors {most} + "
            f"occluders {occluders}) but the library has only {others} more; lower --distractors to at most "
            f"{max(others - occluders, 0)} or add meshes (--mesh)"
        )


def _check_resume(out: Path, config: SweepConfig) -> None:
    """Refuse a folder holding records of a sweep with other outcome settings; a folder whose saved
    settings have no records yet (an earlier start that failed) takes the new settings."""
    saved_path = out / "sweep_config.json"
    if not saved_path.exists():
        return
    records = out / "records.jsonl"
    if not records.is_file() or not records.read_bytes().strip():
        logger.info("%s: no records yet; the saved settings are replaced by this run's", out)
        return
    try:
        saved = json.loads(saved_path.read_text(encoding="utf-8"))
        theirs = SweepConfig.from_dict(saved).outcome_fields()
    except (json.JSONDecodeError, TasksError) as exc:
        raise TasksError(f"{saved_path} is unreadable ({exc}); it belongs to the records beside it: choose another --out") from exc
    mine = config.outcome_fields()
    if theirs != mine:
        diff = {k: (theirs[k], mine[k]) for k in mine if theirs.get(k) != mine[k]}
        raise TasksError(
            f"{out} holds a sweep with different settings {diff} (saved, requested); "
            "resume with the same settings or choose another --out"
        )


def _merged_config(out: Path, config: SweepConfig) -> SweepConfig:
    """The config saved for the folder: this run's, with the factor levels, deciles and methods of
    earlier runs kept (their records stay part of the folder's summary)."""
    saved_path = out / "sweep_config.json"
    if not saved_path.exists() or not (out / "records.jsonl").is_file():
        return config
    saved = SweepConfig.from_dict(json.loads(saved_path.read_text(encoding="utf-8")))
    return dataclasses.replace(
        config,
        methods=tuple(dict.fromkeys([*saved.methods, *config.methods])),
        deciles=tuple(sorted({*saved.deciles, *config.deciles})),
        per_decile=max(saved.per_decile, config.per_decile),
        distractors=tuple(sorted({*saved.distractors, *config.distractors})),
        depth_noise=tuple(sorted({*saved.depth_noise, *config.depth_noise})),
        mask_noise=tuple(sorted({*saved.mask_noise, *config.mask_noise})),
    )


def _set_aside_rescored(store: RecordStore, library: Any, out: Path) -> None:
    """Records scored against other symmetries than their object's current ones (a newer derivation,
    ``sim_scenes.symmetry``) are moved to ``records.rescored.jsonl``, so their scenes run again from
    their seeds (the same scenes and estimates) and are scored anew; nothing is deleted."""
    from tasks.scoring import symmetries_digest

    digests = {}
    stale: dict[str, str] = {}
    legacy = 0
    for record in sweep_records(store):
        if record.R is None or record.obj_id is None:
            continue
        if record.symmetries_digest is None:
            legacy += 1
            continue
        obj_id = int(record.obj_id)
        if obj_id not in digests:
            digests[obj_id] = symmetries_digest(library.get(obj_id).model_info)
        if record.symmetries_digest != digests[obj_id]:
            stale[record.key] = str(record.obj_name or obj_id)
    if stale:
        moved = store.set_aside(set(stale), out / "records.rescored.jsonl")
        logger.warning(
            "%s: %d records were scored against other symmetries than their objects' current ones (%s); "
            "they are kept in records.rescored.jsonl and their scenes run again", out, moved, ", ".join(sorted(set(stale.values()))),
        )
    if legacy:
        logger.warning(
            "%s: %d records predate the symmetry digest (before the symmetry fix); those of objects whose derived "
            "symmetries changed since (051_large_clamp, 021_bleach_cleanser, custom meshes with turns off the "
            "bbox centre or the frame's axes) keep their old scores: move them out of records.jsonl to re-run them",
            out, legacy,
        )


def validate_sweep(config: SweepConfig, library: Any = None) -> list[str]:
    """Everything a sweep needs, checked before its folder is claimed: the custom meshes, the
    object pool, every method (a plug-in imports, a learned method's weights load), the grasp
    planner. Returns the pool. ``library``: the sweep's (``sweep_library``), built here if not given."""
    library = sweep_library(config) if library is None else library
    _check_scene_sizes(config, library)
    pool = default_pool(config, library)
    for method in config.methods:
        from tasks.methods import build_estimator

        build_estimator(method, config.weights.get(method), seed=config.seed)  # raises naming the problem
    grasp_planner(config.grasp_planner)  # every worker loads it
    return pool


def run_sweep(config: SweepConfig, out_dir: str | os.PathLike[str], progress: bool = True) -> dict[str, Any]:
    """Run (or resume) a sweep; writes every output under ``out_dir`` and returns the summary."""
    out = Path(out_dir)
    _check_writable(out)
    library = sweep_library(config)
    pool = validate_sweep(config, library)  # before the folder is claimed: a failed start leaves no settings behind
    out.mkdir(parents=True, exist_ok=True)
    with _folder_lock(out):
        return _run_locked(config, out, library, pool, progress)


def _run_locked(config: SweepConfig, out: Path, library: Any, pool: list[str], progress: bool) -> dict[str, Any]:
    from tasks.sweep.report import markdown_report, write_plots

    _check_resume(out, config)
    folder_config = _merged_config(out, config)
    write_json_atomic(out / "sweep_config.json", folder_config.to_dict())
    tasks = plan_instances(config, pool)
    store = RecordStore(out / "records.jsonl")
    _set_aside_rescored(store, library, out)
    items = work_items(config, tasks, store)
    n_records = sum(item.n_records for item in items)
    logger.info("sweep: %d scenes planned, %d records done, %d scenes (%d records) to run", len(tasks), len(store), len(items), n_records)

    recorder = None
    if config.rerun:
        from tasks.recording.scene import library_mesh
        from tasks.recording.sweep import SweepRecorder

        # a fresh recording id per run: a resumed run's file opens beside the earlier one
        recorder = SweepRecorder(out / "sweep.rrd.partial", recording_name=f"{out.name} {time.strftime('%Y-%m-%d %H:%M:%S')}",
                                 object_mesh=functools.partial(library_mesh, library))
    # a step per (scene, sensor cell), numbered by its place in the plan, so that a resumed run's
    # scenes do not start again at 0; scenes are logged in plan order although workers finish out of order
    cells = sensor_cells(config)
    plan_step = {(t.scene_key, c): i * len(cells) + j for i, t in enumerate(tasks) for j, c in enumerate(cells)}

    def logged_cells(item: Any) -> list[Any]:
        return [c for c, ms in item.cells if any(m != ORACLE for m in ms)]

    if recorder is not None:
        recorder.expect(plan_step[(item.task.scene_key, c)] for item in items for c in logged_cells(item))

    bar = tqdm(total=n_records, desc="sweep", unit="record", disable=not progress)
    try:
        factory = functools.partial(InstanceRunner, config, pool)
        workers = config.workers
        if not config.ray_address:  # local processes, or a private Ray instance: this machine's CPUs
            workers = capped_workers(workers, f"about {WORKER_MEMORY_GB:g} GB resident memory each")
        if items and config.executor == "local" and workers > 1:
            # each object's derived data once, split over the processes, not once per worker
            warm_object_caches(config, library, sorted({item.task.target for item in items}), workers)
        with make_executor(config.executor, factory, workers, config.ray_address) as executor:
            for item, (records, logs) in executor.run(items):
                for rec in records:
                    store.add(rec.to_dict())
                if recorder is not None:
                    by_cell = dict(logs)
                    for c in logged_cells(item):
                        step = plan_step[(item.task.scene_key, c)]
                        recorder.submit(step, [dataclasses.replace(it, instance_index=step) for it in by_cell.get(c, [])])
                bar.update(len(records))
    finally:
        bar.close()
        if recorder is not None:
            recorder_close(recorder, out, store, folder_config)

    summary = summarize_records(sweep_records(store), _wanted(folder_config), folder_config.levels())
    summary["config"] = folder_config.to_dict()
    write_json_atomic(out / "summary.json", summary)
    (out / "results.md").write_text(markdown_report(summary), encoding="utf-8")
    write_plots(summary, out)
    return summary


def _wanted(config: SweepConfig) -> list[str]:
    return list(config.methods) + ([ORACLE] if config.pick else [])


def recorder_close(recorder: Any, out: Path, store: RecordStore, config: SweepConfig) -> None:
    """Add the per-decile bar charts, close the recording and compact it into place."""
    try:
        summary = summarize_records(sweep_records(store), _wanted(config), config.levels())
        for method, m in summary["methods"].items():
            recorder.log_decile_scalars(method, [None if d is None else d["ar"] for d in m["per_decile"]], "ar")
            if m.get("pick"):
                recorder.log_decile_scalars(method, [None if d is None else d["success_rate"] for d in m["pick"]["per_decile"]], "pick")
    except TasksError:
        pass  # nothing scored yet: the recording keeps what was logged
    recorder.close()
    from tasks.recording.sweep import place_recording

    place_recording(out / "sweep.rrd.partial", out / "sweep.rrd")
