"""waldo: unseen-object 6D pose estimation under occlusion (WALDO; SAM-6D as the same pipeline with
WALDO's extensions switched off). It takes ``Observation``s and ``ObjectModel``s and never imports
a simulator.

Quick start::

    from waldo import WaldoEstimator, prepare_object_model

    model = prepare_object_model(mesh_mm, obj_id, renderer)         # once per object, cached on disk
    estimator = WaldoEstimator("waldo", weights="waldo/weights/waldo.pt")  # or "sam6d", "waldo-icp"
    poses = estimator.estimate(observation, model)                  # ranked PoseEstimates, or NoEstimate

Names are re-exported lazily, so ``import waldo`` (or ``waldo.types``) does not load torch; the
modules they come from (``waldo.pipeline``, ``waldo.templates``...) stay importable as before.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    # estimators
    "WaldoEstimator": "waldo.pipeline",
    "FpfhIcpEstimator": "waldo.baselines.fpfh_icp",
    "FpfhIcpSettings": "waldo.baselines.fpfh_icp",
    "VitRansacEstimator": "waldo.baselines.vit_ransac",
    "VerifiedEstimator": "waldo.rerank",
    "VerifySettings": "waldo.rerank",
    # configs, presets and weights
    "WaldoConfig": "waldo.config",
    "PRESETS": "waldo.config",
    "preset": "waldo.config",
    "load_config": "waldo.config",
    "load_checkpoint": "waldo.checkpoint",
    "save_checkpoint": "waldo.checkpoint",
    "default_weights_path": "waldo.checkpoint",
    # object models
    "TemplateSettings": "waldo.templates",
    "prepare_object_model": "waldo.templates",
    "load_object_model": "waldo.templates",
    "save_object_model": "waldo.templates",
    # data crossing the estimator's border
    "Observation": "waldo.types",
    "ObjectModel": "waldo.types",
    "TemplateView": "waldo.types",
    "PoseEstimate": "waldo.types",
    "NoEstimate": "waldo.types",
    "EstimateDiagnostics": "waldo.types",
    "Estimator": "waldo.types",
    "TemplateRenderer": "waldo.types",
    # errors
    "WaldoError": "waldo.errors",
    "ObservationError": "waldo.errors",
    "ModelError": "waldo.errors",
    "WeightsError": "waldo.errors",
    "ConfigError": "waldo.errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'waldo' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # cache: later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
