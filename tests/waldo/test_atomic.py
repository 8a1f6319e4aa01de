"""Concurrent writers of one cache entry: unique temporary names, atomic replace, whole files only."""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.waldo.conftest import patterned_box
from waldo.atomic import atomic_open, save_npz_atomic
from waldo.templates import TemplateSettings, load_object_model, prepare_object_model, save_object_model


def _write_repeatedly(source: str, target: str, times: int, barrier: Any) -> None:
    model = load_object_model(Path(source))
    barrier.wait(timeout=60)  # both writers begin together
    for _ in range(times):
        save_object_model(model, Path(target))


def test_two_processes_racing_on_one_template_entry(renderer, tmp_path):
    settings = TemplateSettings(image_px=64, n_points=512, points_per_view=50)
    model = prepare_object_model(patterned_box(seed=3), 5, renderer, settings=settings, cache_dir=tmp_path / "src")
    source = next((tmp_path / "src").glob("*.npz"))
    target = tmp_path / "cache" / source.name
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(2)
    writers = [ctx.Process(target=_write_repeatedly, args=(str(source), str(target), 40, barrier)) for _ in range(2)]
    for w in writers:
        w.start()
    reads = 0
    while any(w.is_alive() for w in writers):
        if target.is_file():
            loaded = load_object_model(target)  # never half a file: ModelError would fail the test
            np.testing.assert_array_equal(loaded.points_mm, model.points_mm)
            reads += 1
        time.sleep(0.002)  # leave the two cores to the writers
    for w in writers:
        w.join()
    assert [w.exitcode for w in writers] == [0, 0]
    assert reads > 0
    assert sorted(p.name for p in target.parent.iterdir()) == [target.name]  # no temporary file left behind
    np.testing.assert_array_equal(load_object_model(target).points_mm, model.points_mm)


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "entry.npz"
    save_npz_atomic(path, a=np.arange(3))
    assert path.is_file() and not path.with_name("entry.npz.npz").exists()  # no suffix appended
    with pytest.raises(RuntimeError), atomic_open(path, "wb") as fh:
        fh.write(b"half")
        raise RuntimeError("interrupted")
    with np.load(path) as z:
        np.testing.assert_array_equal(z["a"], np.arange(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["entry.npz"]


def test_the_two_packages_share_one_helper():
    root = Path(__file__).resolve().parents[2]
    assert (root / "waldo" / "atomic.py").read_text() == (root / "sim_scenes" / "atomic.py").read_text()
