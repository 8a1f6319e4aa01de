"""Sweeps: scenes per visibility decile x factor levels x methods -> scores, picks, tables, plots, rerun.

One *instance* is one seeded scene whose target's visible fraction was requested in one decile
band (or, in a natural-visibility sweep, left to the clutter). Each instance is evaluated in a
grid of factor cells: clutter (``distractors``, a scene of its own per level), depth noise and
mask noise (applied to the one rendered scene). For each cell every method estimates the
target's pose from RGB-D + mask + the CAD model; the estimate is scored with the BOP19 errors
(``tasks.scoring.pose_correctness``), and with ``pick`` a grasp planned from the estimate is
executed by the simulated Robotiq 2F-85 (and once per scene from the ground-truth pose: the oracle).

Outputs under ``out``: ``records.jsonl`` (one ``SweepRecord`` per (instance, cell, method), keys in
``tasks.sweep.plan``; read them with ``sweep_records(RecordStore(path))``), ``summary.json``, ``results.md``, PNG plots, ``sweep.rrd`` and
``sweep_config.json``. A killed run continues where it stopped when the same command runs again:
finished records are kept, missing ones are computed, nothing is counted twice; a run with more
levels, deciles or methods adds the new cells. A record keeps the digest of the symmetries it was
scored against (``symmetries_digest``); when its object's derived symmetries have changed since, the
resumed run moves it to ``records.rescored.jsonl`` and runs its scene again (the same scene and
estimate, scored anew).

Modules, one job each: ``config`` (what defines a sweep), ``plan`` (instances, cells, keys),
``worker`` (running one scene; ``tasks.sweep.executors`` runs workers here or on Ray), ``summary`` (scores and
factor comparisons), ``records`` (the crash-safe store and ``SweepRecord``, the typed line every reader
gets), ``run`` (the driver that owns the records store).
"""

from tasks.sweep.config import N_DECILES, ORACLE, SweepConfig, decile_band, load_sweep_config
from tasks.sweep.plan import InstanceTask, WorkItem, default_pool, plan_instances, record_key, sensor_cells
from tasks.sweep.records import RecordStore, SweepRecord, sweep_records
from tasks.sweep.run import run_sweep, validate_sweep
from tasks.sweep.summary import paired_difference, summarize_records

__all__ = [
    "N_DECILES",
    "ORACLE",
    "SweepConfig",
    "InstanceTask",
    "RecordStore",
    "SweepRecord",
    "WorkItem",
    "decile_band",
    "default_pool",
    "load_sweep_config",
    "paired_difference",
    "plan_instances",
    "record_key",
    "run_sweep",
    "sensor_cells",
    "summarize_records",
    "sweep_records",
    "validate_sweep",
]
