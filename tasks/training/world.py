"""The training world: MuJoCo table scenes of the object library's training objects (plus procedural
shapes) as a ``waldo.train.data.TrainingWorld``, and the two fixed validation sets of the learning
diagnostics.

waldo never imports the simulator, so this is where the two meet: ``waldo-bench train``
(``tasks.cli.train``) hands ``make_sim_world`` and ``build_validation_sets`` to
``waldo.train.loop.train``, and ``--diagnose`` (``tasks.cli.train_diagnose``) rebuilds the same sets.
``make_sim_world`` is a module-level factory so each data-generation process builds its own world.
"""

from __future__ import annotations

import dataclasses
import logging
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "DECILE_BANDS",
    "VALIDATION_SEEDS",
    "VALIDATION_SPLITS",
    "SimTrainingWorld",
    "build_validation_sets",
    "default_cache_dir",
    "make_sim_world",
]

log = logging.getLogger(__name__)

#: the first seed word after the world seed of the sensor's draws (the scene's own is 11)
SENSOR_STREAM = 13

#: Occlusion bands of the training scenes: frame i asks for band i % 10, so every decile is equally common.
DECILE_BANDS: tuple[tuple[float, float], ...] = tuple((i / 10, (i + 1) / 10) for i in range(10))



class SimTrainingWorld:
    """``waldo.train.data.TrainingWorld`` over MuJoCo table scenes of training objects only.

    Objects: the default library's ``split="train"`` objects plus ``n_procedural`` procedural
    shapes (``sim_scenes.procedural``); validation- and test-split objects are not in this world's
    library, so they can appear neither as targets nor as clutter or occluders. ``split="val"``
    (or ``"test"``) builds an evaluation-only world of that split's objects alone, no procedural
    shapes: the ``unseen`` learning diagnostics are drawn from the val one. Frame ``i`` asks for the
    occlusion band ``DECILE_BANDS[i % 10]`` around a target drawn from all objects, with a
    seed derived from (seed, i); an unmet band falls back to an unconstrained scene.
    Templates are prepared once per object and cached on disk (``waldo.templates``); at most
    ``model_cache`` prepared models (~6 MB each) are kept in memory, and each asset's
    full-resolution mesh is released once its model is prepared (HOPE textures are ~200 MB).

    The benchmark's sensor (``depth_noise_max``, ``mask_noise_max`` > 0): frame ``i``'s depth goes
    through ``sim_scenes.depth_noise.DepthNoiseModel`` at a level drawn uniformly in
    ``[0, depth_noise_max]``, and each instance's visible mask through ``waldo.mask_noise.corrupt_mask``
    at a severity drawn uniformly in ``[0, mask_noise_max]`` per instance, as the sensor cells of a
    sweep deliver them (``tasks.evaluation.sensor``), from generators of (seed, i) of their own; the
    ground truth (poses, ``visib_fract``) stays exact. With ``detector_share`` > 0, that share of
    the frames (drawn per frame) takes every instance's mask from ``rgbd-templates`` instead, on the
    sensed image with the frame's objects as candidates: the best detection of the instance's object,
    as the sweeps' detector masks are chosen (``waldo.detection.match_target``); an instance whose
    object is not detected keeps its mask. At 0 (the defaults) frames are unchanged.
    """

    def __init__(
        self,
        seed: int,
        cache_dir: str | Path,
        n_procedural: int = 40,
        width: int = 640,
        height: int = 480,
        objects: tuple[str, ...] | None = None,
        model_cache: int = 128,
        split: str = "train",
        depth_noise_max: float = 0.0,
        mask_noise_max: float = 0.0,
        detector_share: float = 0.0,
    ) -> None:
        from sim_scenes.mesh_render import MeshRenderer
        from sim_scenes.objects import SPLITS, ObjectLibrary
        from sim_scenes.procedural import register_procedural
        from sim_scenes.scene import SceneConfig, SceneGenerator

        self.seed = int(seed)
        self.cache_dir = Path(cache_dir)
        if not (np.isfinite(depth_noise_max) and depth_noise_max >= 0):
            raise ValueError(f"depth_noise_max={depth_noise_max!r}: pass a depth-noise level >= 0 (1 = the default sensor)")
        if not (np.isfinite(mask_noise_max) and 0 <= mask_noise_max <= 1):
            raise ValueError(f"mask_noise_max={mask_noise_max!r}: pass a mask-noise severity in [0, 1]")
        if not (np.isfinite(detector_share) and 0 <= detector_share <= 1):
            raise ValueError(f"detector_share={detector_share!r}: pass the share of frames with detector masks, in [0, 1]")
        self.depth_noise_max = float(depth_noise_max)
        self.mask_noise_max = float(mask_noise_max)
        self.detector_share = float(detector_share)
        # with the validation objects, so asking to train on one is refused by name; its train split
        # (and so the training world) is the default library's
        default = ObjectLibrary.default(validation=True)
        if split not in SPLITS:
            raise ValueError(f"split={split!r}; expected one of {SPLITS}")
        if split != "train":  # an evaluation-only world (learning diagnostics): never trained on
            objects = None
            n_procedural = 0
        if objects:
            train_assets = [default.get(name) for name in objects]
            refused = [f"{a.name} ({a.split})" for a in train_assets if a.split != "train"]
            if refused:
                from sim_scenes.errors import SimScenesError

                raise SimScenesError(
                    f"{', '.join(refused)} belong to the validation split (val: selection and tuning) or the "
                    f"unseen-object test split and must not be trained on; pick from {default.names(split='train')}"
                )
        else:
            train_assets = [default.get(i) for i in default.ids(split=split)]
        self.library = ObjectLibrary(train_assets, cache_dir=default.cache_dir)
        # Procedural shapes depend only on their own seed, so every process builds the same set.
        pairs = register_procedural(self.library, n_procedural, seed=1234, out_dir=self.cache_dir / "procedural")
        self._procedural_symmetries = {a.obj_id: (s.symmetries_discrete, s.symmetries_continuous) for a, s in pairs}
        self.object_ids = self.library.ids()
        leaked = [a.name for a in self.library if a.split != split]
        if leaked:  # defensive: the evaluation set must never be trained on
            from sim_scenes.errors import SimScenesError

            raise SimScenesError(f"objects {leaked} from another split ended up in the split={split!r} world")
        self._generator = SceneGenerator(self.library)
        self._base = SceneConfig(width=width, height=height, target_split=split)
        self._renderer = MeshRenderer(max_cached_meshes=4)
        self._models: OrderedDict[int, Any] = OrderedDict()
        self._model_cache = model_cache

    # -- TrainingWorld ------------------------------------------------------------------------
    def frame(self, index: int) -> Any:
        from sim_scenes.errors import OcclusionRequestError

        rng = np.random.default_rng([self.seed, 11, index])
        target = self.library.get(int(rng.choice(self.object_ids)))
        band = DECILE_BANDS[index % len(DECILE_BANDS)]
        scene_seed = int(rng.integers(0, 2**31 - 1))
        # Random clutter, independent of the occlusion band; small object sets get fewer of both.
        others = len(self.object_ids) - 1
        occluders = min(self._base.occluders, others)
        distractors = min(int(rng.integers(0, 7)), others - occluders)
        config = dataclasses.replace(
            self._base, targets=(target.name,), visibility=band, seed=scene_seed, distractors=distractors, occluders=occluders
        )
        try:
            frame = self._generator.generate(config)
        except OcclusionRequestError:
            log.debug("frame %d: band %s not met for %s; using an unconstrained scene", index, band, target.name)
            frame = self._generator.generate(dataclasses.replace(config, visibility=None))
        return self._through_sensor(frame, index)

    def _through_sensor(self, frame: Any, index: int) -> Any:
        """``frame`` as the benchmark's sensor delivers it (see the class docstring)."""
        if self.depth_noise_max == 0 and self.mask_noise_max == 0 and self.detector_share == 0:
            return frame
        from sim_scenes.depth_noise import DepthNoiseModel, apply_depth_noise
        from waldo.mask_noise import corrupt_mask

        rng = np.random.default_rng([self.seed, SENSOR_STREAM, index])
        depth = frame.depth_m
        if self.depth_noise_max > 0:
            level = float(rng.uniform(0.0, self.depth_noise_max))
            depth = apply_depth_noise(depth, DepthNoiseModel().at_level(level), rng)
        instances = frame.instances
        if self.detector_share > 0 and rng.random() < self.detector_share:
            instances = self._detected_masks(frame.rgb, depth, frame.K, instances)
        elif self.mask_noise_max > 0:
            instances = tuple(
                dataclasses.replace(inst, mask_visib=corrupt_mask(inst.mask_visib, rng, float(rng.uniform(0.0, self.mask_noise_max))))
                for inst in frame.instances
            )
        return dataclasses.replace(frame, depth_m=depth, instances=instances)

    def _detected_masks(self, rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, instances: tuple[Any, ...]) -> tuple[Any, ...]:
        """Each instance with its object's best ``rgbd-templates`` detection as its visible mask."""
        from waldo.detection import detect_scene_objects, match_target

        detections = detect_scene_objects(
            np.asarray(rgb), np.asarray(depth_m), np.asarray(K), (inst.obj_id for inst in instances), self.object_model
        )
        out = []
        for inst in instances:
            match = match_target(detections, int(inst.obj_id))
            out.append(inst if match.detection is None else dataclasses.replace(inst, mask_visib=np.asarray(match.detection.mask, dtype=bool)))
        return tuple(out)

    def object_model(self, obj_id: int) -> Any:
        from waldo.templates import prepare_object_model

        if obj_id in self._models:
            self._models.move_to_end(obj_id)
            return self._models[obj_id]
        asset = self.library.get(obj_id)
        loaded_here = "mesh_mm" not in vars(asset)
        model = prepare_object_model(
            asset.mesh_mm, obj_id, self._renderer, diameter_mm=asset.model_info.diameter_mm, name=asset.name,
            cache_dir=self.cache_dir / "templates",
        )
        if loaded_here:  # the full-resolution mesh and texture (~200 MB for HOPE) are not needed again
            vars(asset).pop("mesh_mm", None)  # resets the cached_property (the dataclass is frozen)
        self._models[obj_id] = model
        while len(self._models) > self._model_cache:
            self._models.popitem(last=False)
        return model

    def symmetries(self, obj_id: int) -> tuple[np.ndarray, tuple[tuple[np.ndarray, np.ndarray], ...]]:
        if obj_id in self._procedural_symmetries:
            return self._procedural_symmetries[obj_id]
        info = self.library.get(obj_id).model_info
        return info.symmetries_discrete, tuple(info.symmetries_continuous)

    # -- set-up ---------------------------------------------------------------------------------
    def prepare_all(self, progress: bool = True) -> None:
        """Render and cache every object's templates once (workers then only read the cache)."""
        from tqdm import tqdm

        for obj_id in tqdm(self.object_ids, desc="templates", unit="object", disable=not progress):
            self.object_model(obj_id)
        self._models.clear()

    def describe(self) -> dict[str, Any]:
        """The object split and recipe, for the run record, with the object split of each learning
        diagnostics set (``validation_sets``; records without it measured ``unseen`` on the test split)."""
        from sim_scenes.objects import ObjectLibrary

        names = [a.name for a in self.library]
        library = ObjectLibrary.default(validation=True)
        return {
            "objects_train": [n for n in names if not n.startswith("proc_")],
            "procedural_shapes": len(self._procedural_symmetries),
            "occlusion_bands": [list(b) for b in DECILE_BANDS],
            "image_size": [self._base.width, self._base.height],
            "sensor": {"depth_noise_max": self.depth_noise_max, "mask_noise_max": self.mask_noise_max,
                       "detector_share": self.detector_share},
            "validation_sets": {
                name: {"split": split, "world_seed": VALIDATION_SEEDS[name]}
                | ({} if split == "train" else {"objects": library.names(split=split)})
                for name, split in VALIDATION_SPLITS.items()
            },
        }


def make_sim_world(
    seed: int, cache_dir: str, n_procedural: int, width: int, height: int, objects: tuple[str, ...] | None = None,
    split: str = "train", depth_noise_max: float = 0.0, mask_noise_max: float = 0.0, detector_share: float = 0.0,
) -> SimTrainingWorld:
    """Module-level factory so worker processes can build their own world (renderers do not pickle)."""
    return SimTrainingWorld(
        seed, cache_dir, n_procedural, width, height, objects, split=split,
        depth_noise_max=depth_noise_max, mask_noise_max=mask_noise_max, detector_share=detector_share,
    )


#: World seeds of the two fixed validation sets (never a training seed's scenes).
VALIDATION_SEEDS: dict[str, int] = {"seen": 900_001, "unseen": 900_002}
#: The object split of each: ``unseen`` is the validation split (it was the test split before
#: issue 30; the weights records say which in ``data_recipe.validation_sets``).
VALIDATION_SPLITS: dict[str, str] = {"seen": "train", "unseen": "val"}


def build_validation_sets(
    size: int, cache_dir: str, n_procedural: int, width: int, height: int, objects: tuple[str, ...] | None,
    data_cfg: Any, waldo_cfg: Any, progress: bool = False,
) -> list[Any]:
    """The two fixed validation sets of issue 12: ``seen`` (the training objects, in scenes no
    training step draws) and ``unseen`` (the validation split's objects; ``VALIDATION_SPLITS``).
    Pure functions of their seeds, so every run and every resume evaluates the same samples."""
    from waldo.train.validation import build_validation_set

    sets = []
    for name, split in VALIDATION_SPLITS.items():
        world = make_sim_world(VALIDATION_SEEDS[name], cache_dir, n_procedural, width, height, objects, split=split)
        sets.append(build_validation_set(world, name, size, VALIDATION_SEEDS[name], waldo_cfg, data_cfg, progress=progress))
    return sets


def default_cache_dir() -> Path:
    """Where the training world keeps templates and procedural meshes by default: ``train/`` in the
    object library's cache (``sim_scenes.objects.default_cache_dir``)."""
    from sim_scenes.objects import default_cache_dir as library_cache_dir

    return library_cache_dir() / "train"
