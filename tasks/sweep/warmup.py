"""Derive every object's cached data once, split over the sweep's worker processes, before they start.

A sweep worker builds its scene renderer from every library object (decimated scans, downsampled
textures), reads its targets' symmetries, renders their templates and has each learned method
embed them (``waldo.embedding_cache``). On an empty cache each worker used to derive all of it
by itself, so two workers did the same minutes of work twice. The
warm-up hands each object to one process instead; the workers then read the disk cache.

A marker file per (library, pool, cache versions) in the cache folder makes a warm rerun skip the
warm-up without spawning anything. A deleted cache entry under a marker costs only speed: whoever
needs it derives it again, as before.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tasks.sweep.config import SweepConfig
from tasks.sweep.plan import sweep_library

__all__ = ["warm_object_caches"]

logger = logging.getLogger(__name__)

#: bump when the warm-up derives more (or different) entries
_WARMUP_VERSION = 1


class _CacheWarmer:
    """One process's share: an object name in, its cache entries written (nothing returned)."""

    def __init__(self, config: SweepConfig, targets: Sequence[str]) -> None:
        self.config = config
        self.library = sweep_library(config)
        self.targets = set(targets)
        self._renderer: Any = None
        self._estimators: list[Any] | None = None

    def _preparing_estimators(self) -> list[Any]:
        """The sweep's estimators that prepare objects (waldo's template embeddings, cached on disk)."""
        if self._estimators is None:
            import torch

            from tasks.methods import build_estimator

            torch.set_num_threads(1)  # one process per core, as the sweep's workers
            built = [build_estimator(m, self.config.weights.get(m), seed=self.config.seed) for m in self.config.methods]
            self._estimators = [e for e in built if callable(getattr(e, "prepare", None))]
        return self._estimators

    def run(self, name: str) -> str:
        asset = self.library.get(name)
        _ = (asset.render_mesh, asset.collision_parts, asset.size_xyz_mm, asset.diameter_mm)
        if name in self.targets:
            from waldo.templates import prepare_object_model

            if self._renderer is None:
                from sim_scenes.mesh_render import MeshRenderer

                self._renderer = MeshRenderer()
            info = asset.model_info  # the symmetries: the slow part of an untextured scan
            model = prepare_object_model(
                asset.mesh_mm, asset.obj_id, self._renderer, diameter_mm=info.diameter_mm, name=asset.name, progress=False
            )
            for estimator in self._preparing_estimators():
                estimator.prepare(model)
        return name


def _marker(config: SweepConfig, names: Sequence[str], targets: Sequence[str], cache_root: Path) -> Path:
    from sim_scenes.symmetry import SYMMETRY_TOL_FRACTION
    from waldo.templates import CACHE_VERSION, TemplateSettings

    meshes = []
    for spec in config.meshes:  # a custom mesh edited in place gets a new marker
        path = Path(spec.rpartition(":")[0] or spec)
        stat = path.stat() if path.exists() else None
        meshes.append([spec, None if stat is None else [stat.st_size, stat.st_mtime_ns]])
    key = json.dumps([
        _WARMUP_VERSION, sorted(names), sorted(targets), meshes, CACHE_VERSION, str(TemplateSettings()), SYMMETRY_TOL_FRACTION,
        sorted(config.methods), sorted(config.weights.items()),
    ])
    return cache_root / f"warm-v{_WARMUP_VERSION}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.done"


def warm_object_caches(config: SweepConfig, library: Any, pool: Sequence[str], workers: int) -> None:
    """Fill the disk cache for every object of ``library`` (templates and symmetries for ``pool``),
    with up to ``workers`` processes; a no-op when an earlier warm-up of the same objects finished."""
    from sim_scenes.objects import default_cache_dir
    from tasks.sweep.executors import LocalExecutor

    names = list(library.names())
    cache_root = default_cache_dir()
    marker = _marker(config, names, pool, cache_root)
    if marker.is_file():
        return
    # targets first (templates, symmetries): the longest items start early, the short ones fill in
    targets = set(pool)
    order = list(pool) + [n for n in names if n not in targets]
    t0 = time.perf_counter()
    logger.info("sweep: deriving the cached data of %d objects once, over %d process(es)", len(order), workers)
    factory = functools.partial(_CacheWarmer, config, list(pool))
    try:
        with LocalExecutor(factory, min(workers, len(order))) as executor:
            for _ in executor.run(order):
                pass
    except Exception as exc:  # a speed-up only: the workers derive what is missing, and report real errors
        logger.warning("sweep: deriving the object caches up front failed (%s: %s); each worker derives what it needs", type(exc).__name__, exc)
        return
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps({"objects": len(order), "seconds": round(time.perf_counter() - t0, 1), "pid": os.getpid()}))
    logger.info("sweep: object caches ready in %.0f s", time.perf_counter() - t0)
