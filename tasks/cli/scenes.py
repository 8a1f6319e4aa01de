"""``waldo-bench scenes``: generate a BOP dataset of table scenes with controlled occlusion.

Thin: parse the arguments, build the object library and a ``SceneConfig``, and hand over to
``sim_scenes.dataset.generate_dataset`` (which plans the images, seeds each one from --seed
and its index, writes the BOP files crash-safely and resumes an interrupted run).

With ``--executor local --workers 1`` (the default) the scenes render in this process. Otherwise
``sim_scenes.dataset.SceneWorker``s render and encode them in spawned processes or Ray actors
(``tasks.sweep.executors``), and this process alone writes the dataset, in plan order, so the files
and resuming are those of the single-process run.
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

__all__ = ["register"]

log = logging.getLogger(__name__)

#: Deterministic parts of ``frame.meta`` kept in each image's occlusion record (timings are not).
_META_KEYS = ("tries", "search_evaluations", "occluder", "camera", "objects", "max_penetration_mm")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``scenes`` subcommand."""
    parser = subparsers.add_parser(
        "scenes",
        help="generate a BOP dataset of controlled-occlusion scenes",
        description=(
            "Generate N images per requested visibility band as a BOP dataset (models/, test/000001/, "
            "scene_*.json, test_targets_bop19.json, test_targets_all.json). Rerunning the same command "
            "resumes an interrupted run."
        ),
    )
    parser.add_argument("--out", required=True, type=Path, help="dataset root folder (created)")
    bands = parser.add_mutually_exclusive_group(required=True)
    bands.add_argument(
        "--visibility",
        action="append",
        metavar="LO:HI",
        help="visible-fraction band of the occlusion target, e.g. 0.2:0.3 (repeatable)",
    )
    bands.add_argument("--deciles", choices=["all"], help="'all': the ten bands 0.0:0.1 ... 0.9:1.0")
    parser.add_argument("--count", type=int, required=True, metavar="N", help="images per band")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="dataset seed (default 0)")
    parser.add_argument(
        "--objects",
        metavar="NAMES",
        help="comma-separated target object names or ids (default: the --split objects, or the --mesh objects)",
    )
    parser.add_argument(
        "--split",
        choices=["train", "val", "test"],
        help="object split the random targets come from when no --objects or --mesh is given (default test; "
        "val: the validation objects, for selection and tuning). The images still go to the BOP folder test/",
    )
    parser.add_argument("--distractors", type=int, metavar="K", help="clutter objects per scene")
    parser.add_argument(
        "--mesh",
        action="append",
        default=[],
        metavar="PATH[:UNIT]",
        help="add a custom OBJ/STL/PLY mesh (unit mm|cm|m, default mm); repeatable",
    )
    parser.add_argument("--width", type=int, metavar="W", help="image width in pixels")
    parser.add_argument("--height", type=int, metavar="H", help="image height in pixels")
    parser.add_argument("--depth-noise", action="store_true", help="apply the depth-sensor noise model")
    parser.add_argument(
        "--executor",
        choices=["local", "ray"],
        default="local",
        help="where the scenes render: this machine (default) or Ray actors; the files are the same",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="N",
        help="rendering processes (local) or actors (ray); default 1 (local: in this process)",
    )
    parser.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="an existing Ray cluster (`ray start --head` prints it; 'auto' finds a local one); "
        "default with --executor ray: a private instance on this machine",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from sim_scenes.dataset import DECILE_BANDS, parse_visibility_band, plan_requests
    from sim_scenes.errors import OcclusionRequestError

    # Cheap checks first, before any mesh is read.
    bands = list(DECILE_BANDS) if args.deciles == "all" else [parse_visibility_band(b) for b in args.visibility]
    if args.count is None or args.count <= 0:
        raise OcclusionRequestError(f"--count {args.count}: ask for at least one image per band")
    if args.seed < 0:
        raise OcclusionRequestError(f"--seed {args.seed}: the seed must be a non-negative integer")
    if args.distractors is not None and args.distractors < 0:
        raise OcclusionRequestError(f"--distractors {args.distractors}: pass 0 or more clutter objects")
    if args.workers < 1:
        raise OcclusionRequestError(f"--workers {args.workers}: pass 1 or more")
    if args.ray_address and args.executor != "ray":
        raise OcclusionRequestError(f"--ray-address {args.ray_address} needs --executor ray")
    for name in ("width", "height"):
        value = getattr(args, name)
        if value is not None and not 16 <= value <= 4096:
            raise OcclusionRequestError(f"--{name} {value}: expected 16..4096 pixels")
    from tasks.sweep.outputs import check_output_folder

    check_output_folder(Path(args.out))  # a dataset is a folder: a file, an unwritable place or an overlong name fails now

    from sim_scenes.bop import ModelEntry
    from sim_scenes.dataset import ImageRequest, RenderedImage, SceneWorker, SceneWorkerSpec, generate_dataset
    from sim_scenes.objects import parse_mesh_arg

    if args.split is not None and (args.objects or args.mesh):
        raise OcclusionRequestError(
            f"--split {args.split} picks random targets; with --objects or --mesh the targets are those, so pass one or the other"
        )
    library = _library(args.split, args.objects)
    validation_objects = "val" in {a.split for a in library}
    meshes = []
    for text in args.mesh:
        path, unit = parse_mesh_arg(text)
        asset = library.add_mesh(path, unit=unit)
        meshes.append({"path": str(path.resolve()), "unit": unit, "obj_id": asset.obj_id, "name": asset.name})
    if args.objects:
        targets = [library.get(name.strip()).name for name in args.objects.split(",") if name.strip()]
    elif meshes:
        targets = [m["name"] for m in meshes]
    else:
        targets = None
    # several target objects: each image takes one of them in turn as its occlusion target
    # (plan_requests); a single one is the scene config's target
    in_turn = targets is not None and len(targets) > 1
    requests = plan_requests(bands, args.count, args.seed, targets=targets if in_turn and targets is not None else ())
    base = _scene_config(args, None if in_turn else targets)
    resolved: dict[str, Any] = {
        "command": "scenes",
        "bands": [list(b) for b in bands],
        "count_per_band": args.count,
        "seed": args.seed,
        "meshes": meshes,
        "scene_config": json.loads(base.to_json()),
    }
    if in_turn:  # (absent otherwise, so earlier datasets still resume)
        resolved["targets_in_turn"] = targets
    if validation_objects:  # the library the scenes were drawn from (absent: the default 40 objects)
        resolved["library"] = "default+validation"

    def model_for(obj_id: int) -> ModelEntry:
        asset = library.get(obj_id)
        return ModelEntry(obj_id=asset.obj_id, mesh_mm=asset.mesh_mm, info=asset.model_info, name=asset.name)

    spec = SceneWorkerSpec(
        scene_config=base,
        meshes=tuple((m["path"], m["unit"], m["obj_id"]) for m in meshes),
        meta_keys=_META_KEYS,
        validation_objects=validation_objects,
    )
    common: dict[str, Any] = {"meta_keys": spec.meta_keys, "retries": spec.retries, "progress": not args.no_progress}
    if args.executor == "local" and args.workers == 1:
        # In this process, on the library already loaded; the writer works on a second thread.
        worker = SceneWorker(spec, library=library)
        summary = generate_dataset(args.out, requests, worker.render, model_for, resolved, **common)
    else:
        from tasks.sweep.executors import make_executor

        with make_executor(args.executor, spec, args.workers, args.ray_address) as executor:

            def render_many(todo: Sequence[ImageRequest]) -> Iterator[RenderedImage]:
                return (result for _, result in executor.run(todo))

            summary = generate_dataset(args.out, requests, None, model_for, resolved, render_many=render_many, **common)
    log.info(
        "%s: %d images (%d new, %d resumed); occlusion target in the requested band in %d of %d",
        summary.root,
        summary.image_count,
        summary.generated,
        summary.resumed,
        summary.in_band,
        summary.image_count,
    )
    return 0


def _library(split: str | None, objects: str | None) -> Any:
    """The default library, with the validation objects added when the targets are validation
    objects (``--split val``, or one named in ``--objects``): without them it stays the 40 objects
    every earlier dataset was drawn from, so its seeded scenes do not change."""
    from sim_scenes.errors import UnknownObjectError
    from sim_scenes.objects import ObjectLibrary

    with_validation = ObjectLibrary.default(validation=True)

    def is_validation_object(name: str) -> bool:
        try:
            return with_validation.get(name).split == "val"
        except UnknownObjectError:  # a --mesh object (or a typo, named once the meshes are added)
            return False

    named = [name.strip() for name in (objects or "").split(",") if name.strip()]
    if split == "val" or any(is_validation_object(name) for name in named):
        return with_validation
    return ObjectLibrary.default()


def _scene_config(args: argparse.Namespace, targets: list[str] | None) -> Any:
    """The base SceneConfig: library defaults, overridden only by options the user gave."""
    from sim_scenes.depth_noise import DepthNoiseModel
    from sim_scenes.scene import SceneConfig

    overrides: dict[str, Any] = {}
    if targets is not None:
        overrides["targets"] = tuple(targets)
    if args.split is not None:
        overrides["target_split"] = args.split
    if args.distractors is not None:
        overrides["distractors"] = args.distractors
    if args.width is not None:
        overrides["width"] = args.width
    if args.height is not None:
        overrides["height"] = args.height
    if args.depth_noise:
        overrides["depth_noise"] = DepthNoiseModel(enabled=True).to_dict()
    return SceneConfig(**overrides)
