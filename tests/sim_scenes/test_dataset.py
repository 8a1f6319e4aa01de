import dataclasses
from pathlib import Path

import numpy as np
import pytest
from bop_fixtures import model_for, synthetic_frame

from sim_scenes.bop import BopDataset
from sim_scenes.dataset import (
    DECILE_BANDS,
    DatasetConfigMismatchError,
    ImageRequest,
    generate_dataset,
    image_seed,
    parse_visibility_band,
    plan_requests,
    render_image,
)
from sim_scenes.errors import OcclusionRequestError, SimScenesError

BANDS = [(0.0, 0.1), (0.4, 0.5), (0.9, 1.0)]
CONFIG = {"bands": BANDS, "count": 2, "seed": 5, "scene": {"distractors": 0}}


def render(request: ImageRequest):
    return synthetic_frame(request.seed, request.visibility)


def _files(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_plan_is_band_major_with_stable_distinct_seeds():
    plan = plan_requests(BANDS, 2, seed=5)
    assert [r.im_id for r in plan] == list(range(6))
    assert [r.visibility for r in plan] == [BANDS[0]] * 2 + [BANDS[1]] * 2 + [BANDS[2]] * 2
    assert len({r.seed for r in plan}) == 6
    assert plan == plan_requests(BANDS, 2, seed=5)
    assert plan[0].seed == image_seed(5, 0) != image_seed(6, 0)
    assert len(plan_requests(DECILE_BANDS, 1, seed=0)) == 10 and DECILE_BANDS[-1] == (0.9, 1.0)


def test_several_targets_take_turns_and_one_target_leaves_the_plan_as_it_was():
    plan = plan_requests(BANDS, 2, seed=5, targets=("mug", "can", "box"))
    assert [r.target for r in plan] == ["mug", "can", "box", "mug", "can", "box"]
    assert [r.seed for r in plan] == [r.seed for r in plan_requests(BANDS, 2, seed=5)]  # the same scenes' seeds
    assert plan_requests(BANDS, 2, seed=5, targets=("mug",)) == plan_requests(BANDS, 2, seed=5)
    assert all(r.target is None for r in plan_requests(BANDS, 2, seed=5))


def test_bad_requests_say_what_to_do():
    with pytest.raises(OcclusionRequestError, match="expected LO:HI"):
        parse_visibility_band("0.2-0.3")
    with pytest.raises(OcclusionRequestError, match="must be numbers"):
        parse_visibility_band("a:b")
    with pytest.raises(OcclusionRequestError, match="0 <= LO < HI <= 1"):
        parse_visibility_band("0.5:0.4")
    with pytest.raises(OcclusionRequestError, match="0 <= LO < HI <= 1"):
        parse_visibility_band("0.5:1.5")
    assert parse_visibility_band("0.2:0.3") == (0.2, 0.3)
    with pytest.raises(OcclusionRequestError, match="at least one image"):
        plan_requests(BANDS, 0, seed=1)
    with pytest.raises(OcclusionRequestError, match="no visibility band"):
        plan_requests([], 3, seed=1)


def test_generation_is_deterministic_and_records_occlusion(tmp_path):
    plan = plan_requests(BANDS, 2, seed=5)
    summary = generate_dataset(tmp_path / "a", plan, render, model_for, CONFIG, progress=False)
    generate_dataset(tmp_path / "b", plan, render, model_for, CONFIG, progress=False)
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    assert "generation_config.json" in a and "models/obj_000002.png" in a
    assert summary.generated == 6 and summary.resumed == 0 and summary.in_band == 6
    ds = BopDataset(tmp_path / "a")
    meta = ds.image_meta(1, 4)
    assert meta["requested_visibility"] == [0.9, 1.0] and meta["in_band"]
    assert meta["meta"]["seed"] == plan[4].seed and "tries" in meta["meta"]
    assert "timings_s" not in meta["meta"]  # only deterministic meta is stored
    assert summary.visib_fract[(1, 0)] < 0.1


class Crash(Exception):
    pass


def test_interrupted_run_resumes_to_identical_output(tmp_path):
    plan = plan_requests(BANDS, 2, seed=5)
    generate_dataset(tmp_path / "full", plan, render, model_for, CONFIG, progress=False)

    def crashing_render(request):
        if request.im_id == 3:
            raise Crash("killed while rendering image 3")
        return render(request)

    # flush_interval_s=0: indexes are committed after every image, as a long run would between crashes.
    with pytest.raises(Crash):
        generate_dataset(tmp_path / "part", plan, crashing_render, model_for, CONFIG, progress=False, flush_interval_s=0)
    assert BopDataset(tmp_path / "part").image_ids(1) == [0, 1, 2]

    summary = generate_dataset(tmp_path / "part", plan, render, model_for, CONFIG, progress=False)
    assert (summary.resumed, summary.generated) == (3, 3)
    full, part = _files(tmp_path / "full"), _files(tmp_path / "part")
    assert full.keys() == part.keys() and all(full[k] == part[k] for k in full)

    # A third run finds everything done and changes nothing.
    again = generate_dataset(tmp_path / "part", plan, render, model_for, CONFIG, progress=False)
    assert (again.resumed, again.generated) == (6, 0) and _files(tmp_path / "part") == full


def test_existing_dataset_with_other_config_is_refused(tmp_path):
    plan = plan_requests(BANDS, 1, seed=5)
    generate_dataset(tmp_path / "d", plan, render, model_for, CONFIG, progress=False)
    with pytest.raises(DatasetConfigMismatchError, match=r"differs in: config\.seed.*choose another --out"):
        generate_dataset(tmp_path / "d", plan, render, model_for, {**CONFIG, "seed": 6}, progress=False)
    with pytest.raises(DatasetConfigMismatchError, match="image_count"):
        generate_dataset(tmp_path / "d", plan_requests(BANDS, 2, seed=5), render, model_for, CONFIG, progress=False)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetConfigMismatchError, match="not empty"):
        generate_dataset(tmp_path / "other", plan, render, model_for, CONFIG, progress=False)


def test_unmet_band_retries_with_derived_seeds_then_fails_clearly(tmp_path):
    plan = plan_requests(BANDS, 1, seed=5)

    def picky_render(request):
        if request.im_id == 1 and request.attempt < 2:
            raise OcclusionRequestError("target visibility 0.7 outside [0.4, 0.5)")
        return render(request)

    generate_dataset(tmp_path / "a", plan, picky_render, model_for, CONFIG, progress=False)
    meta = BopDataset(tmp_path / "a").image_meta(1, 1)["meta"]
    assert meta["attempt"] == 2 and meta["seed"] != plan[1].seed
    generate_dataset(tmp_path / "b", plan, picky_render, model_for, CONFIG, progress=False)
    assert _files(tmp_path / "a") == _files(tmp_path / "b")

    with pytest.raises(OcclusionRequestError, match=r"image 1: visibility band \[0.4, 0.5\) was not met in 2 scenes"):
        generate_dataset(tmp_path / "c", plan, picky_render, model_for, CONFIG, progress=False, retries=1)
    assert BopDataset(tmp_path / "c").image_ids(1) == [0]  # the completed image is kept


def test_results_in_any_order_are_written_in_plan_order(tmp_path):
    """render_many (worker processes, Ray actors) may finish images in any order and re-run one;
    the files are those of the serial run."""
    plan = plan_requests(BANDS, 2, seed=5)
    generate_dataset(tmp_path / "serial", plan, render, model_for, CONFIG, progress=False)
    asked = []

    def out_of_order(todo):
        asked.append([r.im_id for r in todo])
        results = [render_image(render, r) for r in todo]
        return [*reversed(results), results[0]]  # the last: a re-run of an item whose worker died

    summary = generate_dataset(tmp_path / "many", plan, None, model_for, CONFIG, progress=False, render_many=out_of_order)
    assert asked == [list(range(6))] and summary.generated == 6
    assert _files(tmp_path / "many") == _files(tmp_path / "serial")


def test_interrupted_render_many_resumes_to_identical_output(tmp_path):
    plan = plan_requests(BANDS, 2, seed=5)
    generate_dataset(tmp_path / "full", plan, render, model_for, CONFIG, progress=False)

    def dies_after_three(todo):
        for i in (1, 0, 3):  # image 3 arrives before 2, so it is held back and lost with the run
            yield render_image(render, todo[i])
        raise Crash("the driver lost its workers")

    with pytest.raises(Crash):
        generate_dataset(tmp_path / "part", plan, None, model_for, CONFIG, progress=False, render_many=dies_after_three)
    assert BopDataset(tmp_path / "part").image_ids(1) == [0, 1]

    def in_order(todo):
        return [render_image(render, r) for r in todo]

    summary = generate_dataset(tmp_path / "part", plan, None, model_for, CONFIG, progress=False, render_many=in_order)
    assert (summary.resumed, summary.generated) == (2, 4)
    assert _files(tmp_path / "part") == _files(tmp_path / "full")
    with pytest.raises(SimScenesError, match="exactly one of render and render_many"):
        generate_dataset(tmp_path / "part", plan, render, model_for, CONFIG, progress=False, render_many=in_order)


def test_resume_brings_derived_symmetries_up_to_date_and_leaves_images_alone(tmp_path, caplog):
    plan = plan_requests(BANDS, 2, seed=5)
    generate_dataset(tmp_path / "ds", plan, render, model_for, CONFIG, progress=False)
    before = _files(tmp_path / "ds")
    written = BopDataset(tmp_path / "ds").models_info
    obj_id = min(written)
    half_turns = np.stack([written[obj_id].symmetries_discrete[0], np.diag([1.0, -1.0, -1.0, 1.0])])

    def newer_model_for(i, order=slice(None)):  # a newer version derives a half turn the old one missed
        entry = model_for(i)
        if i != obj_id:
            return entry
        return dataclasses.replace(entry, info=dataclasses.replace(entry.info, symmetries_discrete=half_turns[order]))

    with caplog.at_level("WARNING"):
        summary = generate_dataset(tmp_path / "ds", plan, render, newer_model_for, CONFIG, progress=False)
    assert (summary.resumed, summary.generated) == (6, 0)
    assert f"obj_id {obj_id}" in caplog.text and "models_info updated" in caplog.text
    refreshed = BopDataset(tmp_path / "ds").models_info
    np.testing.assert_allclose(refreshed[obj_id].symmetries_discrete, half_turns)
    after = _files(tmp_path / "ds")
    changed = {k for k in before if before[k] != after[k]}
    assert changed == {"models/models_info.json", "models_eval/models_info.json"}

    # the same symmetries again (in any order): nothing is rewritten or reported
    caplog.clear()
    with caplog.at_level("WARNING"):
        generate_dataset(tmp_path / "ds", plan, render, lambda i: newer_model_for(i, slice(None, None, -1)), CONFIG, progress=False)
    assert "models_info updated" not in caplog.text and _files(tmp_path / "ds") == after
