"""sim_scenes: MuJoCo table scenes with controllable occlusion and exact BOP ground truth.

Quick start::

    from sim_scenes import ObjectLibrary, SceneConfig, SceneGenerator

    with SceneGenerator(ObjectLibrary.default()) as generator:
        frame = generator.generate(SceneConfig(visibility=(0.3, 0.4), seed=0))
    frame.target.visib_fract  # in [0.3, 0.4)

Names are re-exported lazily, so ``import sim_scenes.types`` or ``sim_scenes.conventions``
does not load MuJoCo. Rendering needs ``MUJOCO_GL`` (``egl`` or ``osmesa``) set before
MuJoCo is imported; it defaults to ``egl`` here when unset.
"""

from __future__ import annotations

import importlib
import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede `import mujoco`

_EXPORTS = {
    # objects
    "ObjectLibrary": "sim_scenes.objects",
    "ObjectAsset": "sim_scenes.objects",
    "CollisionPart": "sim_scenes.objects",
    "RenderMesh": "sim_scenes.objects",
    "TEST_OBJECTS": "sim_scenes.objects",
    "VALIDATION_OBJECTS": "sim_scenes.objects",
    "SPLITS": "sim_scenes.objects",
    # scenes and rendering
    "SceneConfig": "sim_scenes.scene",
    "SceneConfigError": "sim_scenes.scene",
    "SceneGenerator": "sim_scenes.scene",
    "SceneRenderer": "sim_scenes.render",
    "PixelWindow": "sim_scenes.render",
    "Lighting": "sim_scenes.render",
    "TableLook": "sim_scenes.render",
    # occlusion control
    "DECILES": "sim_scenes.occlusion",
    "check_band": "sim_scenes.occlusion",
    "in_band": "sim_scenes.occlusion",
    # data and errors
    "Frame": "sim_scenes.types",
    "InstanceGT": "sim_scenes.types",
    "ModelInfo": "sim_scenes.types",
    "SimScenesError": "sim_scenes.errors",
    "UnknownObjectError": "sim_scenes.errors",
    "MeshError": "sim_scenes.errors",
    "OcclusionRequestError": "sim_scenes.errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'sim_scenes' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # cache: later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
