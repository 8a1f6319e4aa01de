"""The sweep's warm-up derives each object's cached data once, then a marker lets a warm rerun
skip it without building anything."""

import logging

from sim_scenes.objects import ObjectLibrary
from tasks.sweep.config import SweepConfig
from tasks.sweep.warmup import warm_object_caches


def test_the_warm_up_runs_once_per_object_set_and_then_skips(tmp_path, monkeypatch, caplog):
    # the shared cache keeps the derived meshes, so only the marker's folder is fresh here
    marker_root = tmp_path / "cache"
    monkeypatch.setattr("sim_scenes.objects.default_cache_dir", lambda: marker_root)
    config = SweepConfig(methods=("fpfh-icp",), deciles=(0,), per_decile=1, seed=3)
    library = ObjectLibrary.default()
    with caplog.at_level(logging.INFO, logger="tasks.sweep.warmup"):
        warm_object_caches(config, library, ["ketchup"], workers=1)
    assert "deriving the cached data of 40 objects" in caplog.text
    markers = list(marker_root.glob("warm-*.done"))
    assert len(markers) == 1
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="tasks.sweep.warmup"):
        warm_object_caches(config, library, ["ketchup"], workers=1)
    assert caplog.text == ""  # nothing derived, nothing spawned
