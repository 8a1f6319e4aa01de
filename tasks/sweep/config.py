"""What defines a sweep: ``SweepConfig`` (saved beside its outputs) and its YAML/JSON loader."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tasks.errors import TasksError

__all__ = [
    "N_DECILES",
    "ORACLE",
    "DEFAULT_DISTRACTORS",
    "FACTORS",
    "SPLITS",
    "SweepConfig",
    "decile_band",
    "load_sweep_config",
    "parse_levels",
]

N_DECILES = 10
ORACLE = "oracle"
#: Clutter objects of a scene when the sweep does not say (the level whose keys carry no tag).
DEFAULT_DISTRACTORS = 3
#: The object splits a sweep's targets can be drawn from (``SweepConfig.split``).
SPLITS = ("test", "val")
#: The factors a sweep crosses with the deciles, in the order of a record key's tags.
FACTORS = ("distractors", "depth_noise", "mask_noise", "masks")


def decile_band(decile: int) -> tuple[float, float]:
    """The requested visibility band of a decile: [d/10, (d+1)/10), the last one closed at 1.0."""
    if not 0 <= decile < N_DECILES:
        raise TasksError(f"decile {decile} is outside 0..9 (0 = 0-10 % visible, 9 = 90-100 %)")
    return decile / N_DECILES, (decile + 1) / N_DECILES


def parse_levels(name: str, value: Any, kind: type = float) -> tuple[Any, ...]:
    """Factor levels from ``"0,0.5,1"``, a number or a list; sorted, duplicates dropped."""
    if value is None:
        raise TasksError(f"{name}: no levels given; pass a comma-separated list such as 0,0.5,1")
    items = [v.strip() for v in value.split(",") if v.strip()] if isinstance(value, str) else (
        list(value) if isinstance(value, list | tuple) else [value]
    )
    if not items:
        raise TasksError(f"{name}: no levels given; pass a comma-separated list such as 0,0.5,1")
    levels: list[Any] = []
    for item in items:
        try:
            number = float(item)
        except (TypeError, ValueError) as exc:
            raise TasksError(f"{name}: level {item!r} is not a number; pass a comma-separated list such as 0,0.5,1") from exc
        if isinstance(item, bool) or not math.isfinite(number) or number < 0:
            raise TasksError(f"{name}: level {item!r}; levels are finite numbers >= 0")
        if kind is int:
            if number != int(number):
                raise TasksError(f"{name}: level {item!r} is not a whole number of objects")
            levels.append(int(number))
        else:
            levels.append(number)
    return tuple(sorted(set(levels)))


@dataclass(frozen=True)
class SweepConfig:
    """Everything that defines a sweep (the resolved config is saved beside its outputs).

    methods: built-in names (``waldo``, ``sam6d``, ``vit-ransac``, ``fpfh-icp``) or a user's
        ``package.module:Name``, each optionally suffixed ``+verify`` / ``+verify-icp`` (its first 9
        hypotheses re-ranked by waldo's verification, ``waldo.rerank``). weights: method -> checkpoint
        path (default: shipped weights); a suffixed learned method's goes to its base.
    deciles: which visibility deciles (0 = 0-10 % visible ... 9 = 90-100 %).
    natural: no occlusion control: ``10 x per_decile`` clutter scenes whose target visibility
        falls as it happens (``--deciles natural``); ``deciles`` is then ignored.
    per_decile: instances per decile. objects: target pool (default: the ``split``'s objects and
        the ``meshes``; with ``pick`` only the objects that fit the gripper, and the meshes).
    split: the objects the targets are drawn from: ``test`` (the unseen test split of the built-in
        40 objects, what published tables read) or ``val`` (the validation objects 301..309, what
        methods and settings are selected on; their library, ``ObjectLibrary.default(validation=True)``,
        also lends them as clutter). A ``test`` sweep's scenes and records are those of earlier versions.
    meshes: ``PATH[:UNIT]`` custom meshes added to the library (unit mm|cm|m, default mm).
    Factors, each a tuple of levels crossed with the deciles into a grid:
        distractors: clutter objects per scene; depth_noise: depth-noise level (0 = exact, 1 =
        the default sensor model, linear in between and beyond); mask_noise: mask corruption
        severity in [0, 1] (0 = ground-truth visible mask); masks: the mask source, ``gt`` or
        ``detector`` (``rgbd-templates`` detections; mask noise applies to ``gt`` only).
    grasp_planner: None (``grasp_from_pose`` on each method's estimate, as always), ``pose`` (the
        same grasps through ``tasks.grasping.planners``, the record's pick naming the planner and its plan),
        ``antipodal`` (model-free, on the sensed depth and mask) or a ``package.module:Name`` planner
        (``tasks.grasping.planners``); the oracle's picks stay the built-in planner on the true pose.
    workers: processes or Ray actors (each builds its own renderers and estimators).
    executor: ``local`` (this machine's processes) or ``ray`` (actors on a Ray cluster at
        ``ray_address``, or a private local instance when it is None); see ``tasks.sweep.executors``.
    estimate_timeout: seconds one estimate may take before it is recorded as a miss with status
        ``timeout`` (None: no limit); not an outcome setting, so a resumed run may change it.
    robot: what executes the picks: ``floating`` (the free-floating 2F-85) or ``ur5e`` (the 2F-85
        on a UR5e beside the table; ``tasks.grasping.arm_pick``): of a planner's ranked grasps the first it
        can reach is executed, and a grasp out of reach fails as ``unreachable``.

    A config read from YAML/JSON is checked key by key: booleans must be real booleans (``true``,
    not ``"no"``), counts whole numbers, and a wrong type names the key, the value and the form.
    """

    methods: tuple[str, ...] = ("waldo", "sam6d")
    deciles: tuple[int, ...] = tuple(range(N_DECILES))
    per_decile: int = 3
    seed: int = 0
    pick: bool = False
    rerun: bool = False
    grasp_planner: str | None = None
    weights: Mapping[str, str] = field(default_factory=dict)
    objects: tuple[str, ...] = ()
    split: str = "test"
    distractors: tuple[int, ...] = (DEFAULT_DISTRACTORS,)
    depth_noise: tuple[float, ...] = (0.0,)
    mask_noise: tuple[float, ...] = (0.0,)
    masks: tuple[str, ...] = ("gt",)
    meshes: tuple[str, ...] = ()
    natural: bool = False
    width: int = 640
    height: int = 480
    workers: int = 2
    executor: str = "local"
    ray_address: str | None = None
    estimate_timeout: float | None = None
    robot: str = "floating"

    def __post_init__(self) -> None:
        from tasks.methods import parse_methods

        for name in _BOOLEANS:
            value = getattr(self, name)
            if not isinstance(value, bool):  # a YAML "no" is a non-empty string: truthy
                raise TasksError(f"{name}={value!r}: expected a boolean; write {name}: true or {name}: false (unquoted)")
        for name, minimum in _WHOLE_NUMBERS.items():
            _check_whole(name, getattr(self, name), minimum, example=getattr(SweepConfig, name))
        if self.estimate_timeout is not None:
            t = self.estimate_timeout
            if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or t <= 0:
                raise TasksError(f"estimate_timeout={t!r}: expected a number of seconds > 0 (or leave it out for no limit)")
        object.__setattr__(self, "methods", tuple(parse_methods(",".join(self.methods))))
        object.__setattr__(self, "deciles", tuple(sorted(set(_decile_ints(self.deciles)))))
        object.__setattr__(self, "objects", tuple(self.objects))
        if not isinstance(self.split, str) or self.split not in SPLITS:
            raise TasksError(
                f"split={self.split!r}: choose one of {list(SPLITS)} (test: the unseen test objects, what tables "
                "publish; val: the validation objects 301..309, what methods and settings are selected on)"
            )
        if not isinstance(self.weights, Mapping):
            raise TasksError(f"weights={self.weights!r}: expected a mapping of method to checkpoint, e.g. weights: {{waldo: w.pt}}")
        object.__setattr__(self, "weights", dict(self.weights))
        object.__setattr__(self, "distractors", parse_levels("distractors", self.distractors, int))
        object.__setattr__(self, "depth_noise", parse_levels("depth_noise", self.depth_noise))
        object.__setattr__(self, "mask_noise", parse_levels("mask_noise", self.mask_noise))
        object.__setattr__(self, "meshes", tuple(_absolute_mesh(m) for m in self.meshes))
        from tasks.evaluation.sensor import MASK_SOURCES

        masks = [self.masks] if isinstance(self.masks, str) else list(self.masks)
        masks = [m.strip() for v in masks for m in str(v).split(",") if m.strip()]
        bad_sources = sorted(set(masks) - set(MASK_SOURCES))
        if bad_sources or not masks:
            raise TasksError(f"masks {bad_sources or masks}: choose from {list(MASK_SOURCES)} (comma-separated for both)")
        object.__setattr__(self, "masks", tuple(m for m in MASK_SOURCES if m in masks))
        if "gt" not in self.masks and any(m > 0 for m in self.mask_noise):
            raise TasksError(
                f"mask_noise levels {list(self.mask_noise)} corrupt the ground-truth mask, but masks={list(self.masks)}; "
                "add gt to the mask sources (--masks gt,detector) or drop the mask-noise levels"
            )
        bad = [m for m in self.mask_noise if m > 1.0]
        if bad:
            raise TasksError(f"mask_noise levels {bad}: a corruption severity lies in [0, 1]")
        for d in self.deciles:
            decile_band(d)
        if not self.deciles and not self.natural:
            raise TasksError("a sweep needs at least one decile (e.g. --deciles all, or --deciles natural)")
        from sim_scenes.pick_scene import ROBOTS

        if self.robot not in ROBOTS:
            raise TasksError(f"robot={self.robot!r}: choose one of {list(ROBOTS)}")
        from tasks.sweep.executors import EXECUTORS

        if self.executor not in EXECUTORS:
            raise TasksError(f"executor={self.executor!r}: choose one of {list(EXECUTORS)}")
        if self.ray_address and self.executor != "ray":
            raise TasksError(f"ray_address={self.ray_address!r} needs executor 'ray'")
        unknown = sorted(set(self.weights) - set(self.methods))
        if unknown:
            raise TasksError(f"weights given for {unknown}, which are not among the methods {list(self.methods)}")
        from tasks.methods import LEARNED_METHODS, is_learned

        unweighted = sorted(m for m in self.weights if not is_learned(m))
        if unweighted:
            raise TasksError(
                f"weights given for {', '.join(unweighted)}, which loads no weights; only the learned methods "
                f"{', '.join(LEARNED_METHODS)} take a checkpoint: drop {unweighted[0]}=... from --weights (or the weights key)"
            )

    def levels(self) -> dict[str, tuple[Any, ...]]:
        """Each factor's levels."""
        return {name: getattr(self, name) for name in FACTORS}

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SweepConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise TasksError(f"sweep config: unknown keys {unknown}; known keys are {sorted(known)}")
        kwargs = dict(data)
        if kwargs.get("deciles") == "natural":
            kwargs["deciles"], kwargs["natural"] = list(range(N_DECILES)), True
        for key in ("methods", "deciles", "objects", "meshes"):
            if key in kwargs and kwargs[key] is not None:
                value = kwargs[key]
                if key == "deciles" and value == "all":
                    value = list(range(N_DECILES))
                if isinstance(value, str):
                    value = [v.strip() for v in value.split(",") if v.strip()]
                if key == "deciles":
                    value = _decile_ints(value)
                elif not isinstance(value, list | tuple):
                    raise TasksError(f"{key}={value!r}: expected a list or a comma-separated string")
                kwargs[key] = tuple(value)
        return cls(**kwargs)

    def outcome_fields(self) -> dict[str, Any]:
        """The fields that change what a record contains (a resumed run must agree on them).
        Factor levels, deciles, methods and counts are not among them: a changed grid adds its
        new cells beside the old ones."""
        d = self.to_dict()
        return {k: d[k] for k in ("seed", "pick", "grasp_planner", "weights", "objects", "split", "meshes", "natural", "width", "height", "robot")}


#: The boolean settings (a YAML ``"no"`` is a string, which would read as true).
_BOOLEANS = ("pick", "rerun", "natural")
#: The whole-number settings and their smallest value.
_WHOLE_NUMBERS = {"per_decile": 1, "seed": 0, "width": 1, "height": 1, "workers": 1}


def _check_whole(name: str, value: Any, minimum: int, example: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise TasksError(f"{name}={value!r}: expected a whole number >= {minimum}, e.g. {name}: {example}")


def _decile_ints(values: Any) -> list[int]:
    """Decile indices from a list, or from one index (``deciles: 4``, as ``--deciles 4`` reads)."""
    items = [values] if isinstance(values, int | float | str) else values
    problem = TasksError(
        f"deciles={values!r}: expected 'all', 'natural', or decile indices 0..9 as a list or comma-separated (e.g. 0,4,9)"
    )
    if not isinstance(items, list | tuple | set | frozenset):
        raise problem
    out = []
    for v in items:
        if isinstance(v, bool):
            raise problem
        try:
            number = float(v)
        except (TypeError, ValueError) as exc:
            raise problem from exc
        if not math.isfinite(number) or number != int(number):  # int(4.5) would silently be decile 4
            raise problem
        out.append(int(number))
    return out


def _absolute_mesh(spec: str) -> str:
    """``PATH[:UNIT]`` with an absolute path (workers and resumed runs may start elsewhere)."""
    from sim_scenes.objects import parse_mesh_arg

    path, unit = parse_mesh_arg(str(spec))
    return f"{path.expanduser().resolve()}:{unit}"


def load_sweep_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a YAML or JSON sweep config (safe loader) as a dict of ``SweepConfig`` fields."""
    import yaml

    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise TasksError(f"sweep config {p} does not exist") from exc
    except yaml.YAMLError as exc:
        raise TasksError(f"sweep config {p} is not valid YAML/JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise TasksError(f"sweep config {p} must hold a mapping of options, got {type(data).__name__}")
    return data
