import multiprocessing as mp
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.waldo.conftest import patterned_box
from waldo.errors import ModelError
from waldo.templates import (
    TemplateSettings,
    icosphere_view_directions,
    load_object_model,
    mesh_content_hash,
    opposing_pairs,
    prepare_object_model,
    save_object_model,
)


def test_42_views_in_opposing_pairs():
    d = icosphere_view_directions()
    assert d.shape == (42, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    for a, b in opposing_pairs(42):
        np.testing.assert_allclose(d[a], -d[b], atol=1e-9)
    assert len({tuple(np.round(v, 6)) for v in d}) == 42


def test_model_cloud_lies_on_the_mesh_and_normals_point_outward(box_model):
    pts = box_model.points_mm.astype(np.float64)
    half = np.array([40.0, 25.0, 15.0])
    # every point is on the box surface: one coordinate at +-half, the others inside
    on_face = np.isclose(np.abs(pts), half, atol=1.0)
    assert on_face.any(axis=1).mean() > 0.99
    assert (np.abs(pts) <= half + 1.0).all()
    assert (np.einsum("ij,ij->i", box_model.normals, pts) > 0).mean() > 0.95
    assert len(box_model.templates) == 42 and set(np.unique(box_model.point_view)) <= set(range(42))


class CountingRenderer:
    def __init__(self, inner):
        self.inner, self.calls = inner, 0

    def render(self, *args):
        self.calls += 1
        return self.inner.render(*args)


def test_cache_is_keyed_by_content_and_reused(renderer, tmp_path):
    mesh = patterned_box(extents=(40.0, 30.0, 20.0), seed=5)
    counting = CountingRenderer(renderer)
    settings = TemplateSettings(image_px=64, n_points=512, points_per_view=50)
    a = prepare_object_model(mesh, 3, counting, settings=settings, cache_dir=tmp_path)
    assert counting.calls == 42 and len(list(tmp_path.glob("*.npz"))) == 1
    b = prepare_object_model(mesh, 3, counting, settings=settings, cache_dir=tmp_path)
    assert counting.calls == 42  # served from the cache
    np.testing.assert_array_equal(a.points_mm, b.points_mm)
    np.testing.assert_array_equal(a.templates[5].rgb, b.templates[5].rgb)
    recoloured = patterned_box(extents=(40.0, 30.0, 20.0), seed=6)
    assert mesh_content_hash(recoloured) != mesh_content_hash(mesh)


def test_a_truncated_cache_entry_is_rebuilt_with_a_warning(renderer, tmp_path, caplog):
    mesh = patterned_box(extents=(40.0, 30.0, 20.0), seed=7)
    counting = CountingRenderer(renderer)
    settings = TemplateSettings(image_px=64, n_points=512, points_per_view=50)
    first = prepare_object_model(mesh, 3, counting, settings=settings, cache_dir=tmp_path)
    (entry,) = tmp_path.glob("*.npz")
    entry.write_bytes(entry.read_bytes()[:1000])  # a run killed mid-copy, a full disk
    again = prepare_object_model(mesh, 3, counting, settings=settings, cache_dir=tmp_path)
    assert counting.calls == 84  # rendered again
    assert f"template cache entry {entry} is unreadable" in caplog.text and "rebuilding it" in caplog.text
    np.testing.assert_array_equal(again.points_mm, first.points_mm)
    np.testing.assert_array_equal(load_object_model(entry).points_mm, first.points_mm)  # rewritten whole


def test_a_cache_folder_that_is_a_file_is_refused_before_rendering(renderer, tmp_path, monkeypatch):
    blocker = tmp_path / "cache_file"
    blocker.write_text("x")
    counting = CountingRenderer(renderer)
    with pytest.raises(ModelError, match=r"cache_dir .*cache_file is a file, not a folder"):
        prepare_object_model(patterned_box(seed=8), 3, counting, cache_dir=blocker)
    monkeypatch.setenv("WALDO_BENCH_CACHE", str(blocker))
    with pytest.raises(ModelError, match=f"WALDO_BENCH_CACHE={blocker} .*lies under .*which is a file"):
        prepare_object_model(patterned_box(seed=8), 3, counting)
    assert counting.calls == 0 and blocker.read_text() == "x"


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
