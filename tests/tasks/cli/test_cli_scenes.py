import pytest

from tasks.cli import main


def _run(capsys, *argv):
    code = main(["scenes", *argv])
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--visibility", "0.2-0.3"], "expected LO:HI"),
        (["--visibility", "0.6:0.4"], "0 <= LO < HI <= 1"),
        (["--visibility", "0.2:0.3", "--count", "0"], "at least one image"),
        (["--visibility", "0.2:0.3", "--seed", "-1"], "non-negative"),
        (["--visibility", "0.2:0.3", "--distractors", "-2"], "0 or more"),
        (["--visibility", "0.2:0.3", "--width", "3"], "16..4096"),
    ],
)
def test_bad_requests_exit_2_with_a_clear_message(capsys, tmp_path, args, message):
    argv = ["--out", str(tmp_path / "ds"), *args]
    if "--count" not in args:
        argv += ["--count", "1"]
    code, err = _run(capsys, *argv)
    assert code == 2
    assert "waldo-bench scenes: error:" in err and message in err
    assert not (tmp_path / "ds").exists()


def test_bands_are_required_and_exclusive(capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["scenes", "--out", str(tmp_path), "--count", "1"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        main(["scenes", "--out", str(tmp_path), "--count", "1", "--deciles", "all", "--visibility", "0:0.1"])
    assert "not allowed with argument" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# End to end through the real scene generator. Building its renderer (every library mesh in one
# GL context) takes seconds, so all CLI runs here share one generator instance.

TINY = ["--visibility", "0.3:0.8", "--count", "2", "--seed", "3", "--width", "64", "--height", "48", "--distractors", "1"]
_SHARED: dict = {}


@pytest.fixture
def shared_generator(monkeypatch):
    import sim_scenes.scene as scene

    real_cls = _SHARED.setdefault("cls", scene.SceneGenerator)

    def shared(library):
        if "gen" not in _SHARED:
            _SHARED["gen"] = real_cls(library)
        return _SHARED["gen"]

    monkeypatch.setattr(scene, "SceneGenerator", shared)
    return shared


def _files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def full_run(tmp_path_factory, shared_generator, capsys):
    if "full" not in _SHARED:
        root = tmp_path_factory.mktemp("cli") / "full"
        assert main(["scenes", "--out", str(root), *TINY, "--depth-noise", "--no-progress"]) == 0
        _SHARED["full"] = root
    capsys.readouterr()
    return _SHARED["full"]


def test_scenes_writes_a_readable_bop_dataset(full_run):
    import json

    import cv2
    import numpy as np

    from sim_scenes.bop import BopDataset

    ds = BopDataset(full_run)
    assert ds.image_ids(1) == [0, 1]
    config = json.loads((full_run / "generation_config.json").read_text())["config"]
    assert config["seed"] == 3 and config["bands"] == [[0.3, 0.8]]
    assert config["scene_config"]["depth_noise"]["enabled"] is True and config["scene_config"]["width"] == 64
    assert set(ds.models_info) == {gt.obj_id for im in (0, 1) for gt in ds.gt(1, im, masks=False)}
    for im_id in (0, 1):
        frame = ds.load_frame(1, im_id)
        assert frame.rgb.shape == (48, 64, 3) and frame.depth_m.dtype == np.float32
        meta = ds.image_meta(1, im_id)
        assert meta["requested_visibility"] == [0.3, 0.8] and meta["target_gt_id"] == 0
        assert meta["in_band"] and 0.3 <= meta["achieved_visib_fract"] < 0.8
        assert frame.target.visib_fract == meta["achieved_visib_fract"]
        depth_png = cv2.imread(str(full_run / "test" / "000001" / "depth" / f"{im_id:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert depth_png.dtype == np.uint16
        for inst in frame.instances:
            assert not (inst.mask_visib & ~inst.mask_full).any()
            assert inst.px_count_visib == inst.mask_visib.sum() and inst.px_count_all >= inst.mask_full.sum()
            assert inst.px_count_valid == (inst.mask_full & (depth_png > 0)).sum()
            assert inst.visib_fract == pytest.approx(inst.px_count_visib / max(inst.px_count_all, 1))
            assert ds.models_info[inst.obj_id].diameter_mm > 0
    assert {t.im_id for t in ds.targets("occlusion")} == {0, 1}


def test_rerun_resumes_and_other_config_is_refused(full_run, shared_generator, capsys):
    before = _files(full_run)
    assert main(["scenes", "--out", str(full_run), *TINY, "--depth-noise", "--no-progress"]) == 0
    assert _files(full_run) == before
    code = main(["scenes", "--out", str(full_run), *TINY, "--no-progress"])  # depth noise off now
    err = capsys.readouterr().err
    assert code == 2 and "different config" in err and "scene_config.depth_noise" in err and "another --out" in err


def test_interrupted_cli_run_resumes_identically(full_run, shared_generator, tmp_path, monkeypatch, capsys):
    gen = shared_generator(None)
    real_generate = gen.generate
    calls = {"n": 0}

    def interrupted(config):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real_generate(config)

    monkeypatch.setattr(gen, "generate", interrupted)
    out = tmp_path / "part"
    assert main(["scenes", "--out", str(out), *TINY, "--depth-noise", "--no-progress"]) == 130
    assert "rerun the same command to resume" in capsys.readouterr().err
    from sim_scenes.bop import BopDataset

    assert BopDataset(out).image_ids(1) == [0]
    monkeypatch.setattr(gen, "generate", real_generate)
    assert main(["scenes", "--out", str(out), *TINY, "--depth-noise", "--no-progress"]) == 0
    assert _files(out) == _files(full_run)


def test_unknown_object_is_named(capsys, tmp_path):
    code, err = _run(capsys, "--out", str(tmp_path / "x"), "--visibility", "0.2:0.3", "--count", "1", "--objects", "mustard")
    assert code == 2 and "no object named 'mustard'" in err and "006_mustard_bottle" in err


def test_several_objects_are_occlusion_targets_in_turn(shared_generator, tmp_path, capsys):
    # each listed object is the occlusion target of every other image; it used to be the first
    # one in every image, with the others as clutter
    import json

    from sim_scenes.bop import BopDataset

    out = tmp_path / "two"
    argv = ["scenes", "--out", str(out), "--visibility", "0.3:0.9", "--count", "4", "--seed", "3", "--width", "64",
            "--height", "48", "--distractors", "1", "--objects", "025_mug,005_tomato_soup_can", "--no-progress"]
    assert main(argv) == 0
    ds = BopDataset(out)
    names = {i: info.name for i, info in ds.models_info.items()}
    targets = [names[ds.gt(1, im, masks=False)[ds.image_meta(1, im)["target_gt_id"]].obj_id] for im in range(4)]
    assert targets == ["025_mug", "005_tomato_soup_can"] * 2
    config = json.loads((out / "generation_config.json").read_text())["config"]
    assert config["targets_in_turn"] == ["025_mug", "005_tomato_soup_can"] and config["scene_config"]["targets"] == []
    assert main(argv) == 0  # the same command resumes
    capsys.readouterr()


def test_a_full_disk_is_one_line_and_the_run_resumes_identically(full_run, shared_generator, tmp_path, capsys):
    import atomic_files
    from sim_scenes.bop import BopDataset
    from tests.tasks.cli.test_cli_reliability import _FullDisk

    out = tmp_path / "full_disk"
    with pytest.MonkeyPatch.context() as patch:  # the disk fills up at the second image
        patch.setattr(atomic_files, "open", type("Full", (_FullDisk,), {"victim": "/.000001.png."}), raising=False)
        assert main(["scenes", "--out", str(out), *TINY, "--depth-noise", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "000001.png: No space left on device; free space on that disk" in err and "Traceback" not in err
    assert BopDataset(out).image_ids(1) == [0] and not list(out.rglob(".*.tmp"))  # the first image is whole
    assert main(["scenes", "--out", str(out), *TINY, "--depth-noise", "--no-progress"]) == 0
    assert _files(out) == _files(full_run)


def test_split_val_draws_the_targets_from_the_validation_objects(tmp_path, capsys):
    import json

    from sim_scenes.bop import BopDataset
    from sim_scenes.objects import VALIDATION_OBJECTS
    from tasks.evaluation.splits import targets_in_test_split

    code, err = _run(capsys, "--out", str(tmp_path / "x"), *TINY, "--split", "val", "--objects", "025_mug")
    assert code == 2 and "pass one or the other" in err
    out = tmp_path / "val"
    assert main(["scenes", "--out", str(out), *TINY, "--split", "val", "--no-progress"]) == 0
    ds = BopDataset(out)
    names = {i: info.name for i, info in ds.models_info.items()}
    assert {names[t.obj_id] for t in ds.targets("occlusion")} <= VALIDATION_OBJECTS
    assert targets_in_test_split(out) == []  # nothing to warn about: selection may run on it
    config = json.loads((out / "generation_config.json").read_text())["config"]
    assert config["scene_config"]["target_split"] == "val" and config["library"] == "default+validation"
    capsys.readouterr()


def test_a_test_split_dataset_is_named_for_selection(full_run):
    from sim_scenes.bop import BopDataset
    from sim_scenes.objects import TEST_OBJECTS
    from tasks.evaluation.splits import targets_in_test_split

    ds = BopDataset(full_run)
    names = {i: info.name for i, info in ds.models_info.items()}
    found = targets_in_test_split(full_run)
    assert found and set(found) <= TEST_OBJECTS
    assert set(found) == {names[t.obj_id] for t in ds.targets("occlusion")} & TEST_OBJECTS
