"""The grid of a sweep: instances (a seeded scene request per decile), the factor cells each
scene is evaluated in, and the record keys that make resuming and de-duplication exact.

Instance ``i`` of decile ``d`` depends only on (seed, d, i): its target object, its occlusion
request and its scene seed are the same at every factor level. Clutter levels change the scene
(the other objects), so each ``distractors`` level is a scene of its own with the instance's
seed and target; the sensor factors (``depth_noise``, ``mask_noise``) are applied to one rendered
scene, which is therefore generated (and physics-settled) once for all of their levels.

Record key: ``<instance_id>[/x<distractors>][/dn<depth>][/mn<mask>][/det]/<method>``, a tag only
where the level differs from the default (3 distractors, exact depth, ground-truth mask), so a sweep
with the defaults keeps the keys earlier versions wrote. The oracle's pick does not depend on
the sensor: its key has the scene tags only.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tasks.errors import TasksError
from tasks.evaluation.sensor import SensorFactors
from tasks.sweep.config import DEFAULT_DISTRACTORS, N_DECILES, ORACLE, SweepConfig, decile_band

__all__ = [
    "InstanceTask",
    "WorkItem",
    "plan_instances",
    "sensor_cells",
    "record_key",
    "factor_values",
    "default_pool",
    "sweep_library",
    "work_items",
]

#: Decile marker mixed into the seeds of natural-visibility instances (never a decile index).
_NATURAL = 99


@dataclass(frozen=True)
class InstanceTask:
    """One scene of the sweep: decile band (None: natural visibility), index, seed, target and
    the clutter level it is generated with."""

    instance_id: str
    decile: int | None
    index: int
    seed: int
    band: tuple[float, float] | None
    target: str
    distractors: int = DEFAULT_DISTRACTORS

    @property
    def scene_key(self) -> str:
        """The instance and its scene-changing factors: the key prefix of its records."""
        return self.instance_id if self.distractors == DEFAULT_DISTRACTORS else f"{self.instance_id}/x{self.distractors}"


@dataclass(frozen=True)
class WorkItem:
    """What one worker call does: one scene, and per sensor cell the methods still missing."""

    task: InstanceTask
    cells: tuple[tuple[SensorFactors, tuple[str, ...]], ...]

    @property
    def n_records(self) -> int:
        return sum(len(ms) for _, ms in self.cells)


def _tag(value: float) -> str:
    return f"{value:g}"


def record_key(task: InstanceTask, cell: SensorFactors | None, method: str) -> str:
    """The unique key of one (scene, sensor cell, method) record (``cell`` None: the oracle)."""
    parts = [task.scene_key]
    if cell is not None and method != ORACLE:
        if cell.depth_noise:
            parts.append(f"dn{_tag(cell.depth_noise)}")
        if cell.mask_noise:
            parts.append(f"mn{_tag(cell.mask_noise)}")
        if cell.masks != "gt":
            parts.append("det")
    return "/".join([*parts, method])


def factor_values(task: InstanceTask, cell: SensorFactors | None) -> dict[str, Any]:
    """A record's ``factors``: every factor's value (sensor factors None for the oracle)."""
    return {
        "distractors": task.distractors,
        "depth_noise": None if cell is None else cell.depth_noise,
        "mask_noise": None if cell is None else cell.mask_noise,
        "masks": None if cell is None else cell.masks,
    }


def plan_instances(config: SweepConfig, pool: Sequence[str]) -> list[InstanceTask]:
    """Deterministic plan, one task per (instance, distractors level); instance ``i`` of decile
    ``d`` depends only on (seed, d, i), whatever the other deciles, counts and levels."""
    if not pool:
        raise TasksError("the sweep's target object pool is empty")
    tasks = []
    if config.natural:
        specs: Iterable[tuple[int | None, int]] = ((None, i) for i in range(N_DECILES * config.per_decile))
    else:
        specs = ((d, i) for d in config.deciles for i in range(config.per_decile))
    for d, i in specs:
        rng = np.random.default_rng([config.seed, _NATURAL if d is None else d, i])
        target = pool[int(rng.integers(len(pool)))]
        seed = int(rng.integers(2**31 - 1))
        instance_id = f"n-i{i:03d}" if d is None else f"d{d}-i{i:03d}"
        for k in config.distractors:
            tasks.append(
                InstanceTask(
                    instance_id=instance_id, decile=d, index=i, seed=seed,
                    band=None if d is None else decile_band(d), target=target, distractors=int(k),
                )
            )
    return tasks


def sensor_cells(config: SweepConfig) -> list[SensorFactors]:
    """The sensor grid, depth-noise major: every (depth_noise, mask_noise, masks) triple that
    exists (mask noise corrupts ground-truth masks only: a detector cell has mask noise 0)."""
    cells = []
    for dn, src in itertools.product(config.depth_noise, config.masks):
        cells += [SensorFactors(dn, mn, src) for mn in (config.mask_noise if src == "gt" else (0.0,))]
    return cells


def work_items(config: SweepConfig, tasks: Sequence[InstanceTask], done: Any) -> list[WorkItem]:
    """Per scene, the (cell, methods) pairs whose records are not in ``done`` (a key container)."""
    cells = sensor_cells(config)
    items = []
    for task in tasks:
        todo = []
        for cell in cells:
            methods = tuple(m for m in config.methods if record_key(task, cell, m) not in done)
            if methods:
                todo.append((cell, methods))
        oracle_missing = config.pick and record_key(task, None, ORACLE) not in done
        if oracle_missing:
            todo.append((cells[0], (ORACLE,)))
        if todo:
            items.append(WorkItem(task, tuple(todo)))
    return items


def sweep_library(config: SweepConfig) -> Any:
    """The built-in library (with the validation objects when ``config.split`` is ``val``) plus the
    sweep's custom meshes (ids from 1001 in the given order). Every part of a sweep (plan, workers,
    warm-up, recording) builds its library here, so all of them see the same objects."""
    from sim_scenes.objects import ObjectLibrary

    # a test sweep keeps the 40-object library: its seeded scenes stay those of earlier versions
    library = ObjectLibrary.default(validation=config.split == "val")
    for spec in config.meshes:
        path, _, unit = spec.rpartition(":")
        library.add_mesh(path, unit=unit)
    return library


def default_pool(config: SweepConfig, library: Any = None) -> list[str]:
    """The target pool: ``config.objects``, else the ``config.split`` objects and the custom meshes
    (when picking, that split's objects that fit the gripper, and the meshes)."""
    library = sweep_library(config) if library is None else library
    if config.objects:
        return [library.get(o).name for o in config.objects]
    custom = [a.name for a in library if a.source == "custom"]
    pool = [n for n in library.names(split=config.split) if n not in custom]
    if config.pick:
        from tasks.envs.pick_env import PICKABLE_OBJECTS

        pool = [n for n in pool if n in PICKABLE_OBJECTS]
        if not pool and not custom:
            raise TasksError(f"no {config.split}-split object fits the gripper; pass objects=... explicitly")
    return pool + custom
