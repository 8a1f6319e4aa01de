"""Ablation runner and the decile-balanced subset on a tiny rendered BOP dataset."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from sim_scenes.bop import BopDataset, ModelEntry, write_bop_dataset
from sim_scenes.mesh_render import MeshRenderer
from sim_scenes.types import Frame, InstanceGT, ModelInfo
from tasks.evaluation.ablation import Variant, markdown, run_ablation
from tasks.evaluation.estimate import images_per_decile

W, H = 160, 120
K = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])
EXTENTS = np.array([60.0, 40.0, 30.0])


def _frame(renderer, mesh, R, t):
    rgb, depth, mask = renderer.render(mesh, K, R, t, W, H)
    rows, cols = np.nonzero(mask)
    bbox = (int(cols.min()), int(rows.min()), int(np.ptp(cols)), int(np.ptp(rows)))
    gt = InstanceGT(obj_id=1, R_cam_obj=R, t_cam_obj_mm=t, mask_full=mask, mask_visib=mask,
                    px_count_all=int(mask.sum()), px_count_valid=int(mask.sum()), px_count_visib=int(mask.sum()),
                    visib_fract=1.0, bbox_obj=bbox, bbox_visib=bbox)
    seg = np.where(mask, 0, -1).astype(np.int32)
    return Frame(rgb=rgb, depth_m=depth, segmentation=seg, K=K, T_world_cam=np.eye(4), instances=(gt,), target_index=0)


def _write_dataset(root, name="box", images=4):
    mesh = trimesh.creation.box(extents=EXTENTS)
    info = ModelInfo(obj_id=1, diameter_mm=float(np.linalg.norm(EXTENTS)), min_xyz_mm=-EXTENTS / 2, size_xyz_mm=EXTENTS)
    rng = np.random.default_rng(0)
    with MeshRenderer() as renderer:
        frames = [_frame(renderer, mesh, Rotation.random(random_state=rng).as_matrix(), np.array([0.0, 0.0, 450.0]))
                  for _ in range(images)]
    bands = ([(0.9, 1.0)] * 3 + [(0.5, 0.6)])[:images]  # written as if requested in two deciles
    write_bop_dataset(root, frames, [ModelEntry(1, mesh, info, name)], requested_visibility=bands)
    return root


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    return _write_dataset(tmp_path_factory.mktemp("abl"))


def test_images_per_decile_balances_by_requested_band(dataset_root):
    dataset = BopDataset(dataset_root)
    subset = images_per_decile(dataset, 2)
    assert len(subset) == 3  # two of the three decile-9 images, the single decile-5 one
    assert images_per_decile(dataset, None) is None


def test_ablation_scores_every_variant(dataset_root):
    variants = [
        Variant("centroid", "examples.my_estimator:CentroidEstimator"),
        Variant("centroid subset", "examples.my_estimator:CentroidEstimator", group="K"),
    ]
    results = run_ablation(dataset_root, variants, ablation_per_decile=1, progress=False)
    full, subset = results
    assert full["n_instances"] == 4 and subset["n_instances"] == 2
    assert 0.0 <= full["uar"] <= 1.0 and len(full["per_decile_ar"]) == 10
    # all four targets are fully visible, so only the last decile (by GT visibility) is filled
    assert full["per_decile_count"][9] == 4
    assert "| centroid | 4 |" in markdown(results, "cmd")


def test_a_variant_whose_weights_exist_nowhere_is_skipped(dataset_root, tmp_path):
    variants = [
        Variant("centroid", "examples.my_estimator:CentroidEstimator"),
        Variant("waldo on missing weights", "waldo", weights_of="nobody"),
    ]
    results = run_ablation(dataset_root, variants, weights={"nobody": str(tmp_path / "none.pt")}, progress=False)
    assert [r["variant"]["name"] for r in results] == ["centroid"]


def test_an_ablation_on_test_split_targets_warns_naming_them(tmp_path, caplog):
    # the model named as a built-in object: `waldo-bench scenes` records the names in models_names.json
    variants = [Variant("centroid", "examples.my_estimator:CentroidEstimator")]
    for name, warned in (("alphabet_soup", True), ("077_rubiks_cube", False), ("box", False)):
        root = _write_dataset(tmp_path / name, name, images=1)
        caplog.clear()
        with caplog.at_level("WARNING", logger="tasks.evaluation.splits"):
            run_ablation(root, variants, progress=False)
        message = (f"{root}'s targets include test-split objects (alphabet_soup): selection and tuning belong on the "
                   "validation split (waldo-bench scenes --split val ...)")
        assert (message in caplog.text) is warned, name


def test_default_variants_cover_the_papers_ablations():
    from tasks.evaluation.ablation import default_variants

    groups = {v.group for v in default_variants()}
    assert {"methods", "reference", "K", "N", "sampling", "ranking", "augmentation"} <= groups
    noaug = [v for v in default_variants() if v.weights_of == "waldo-noaug"]
    assert len(noaug) == 1 and noaug[0].method == "waldo"


def test_every_default_variant_is_a_valid_config():
    from tasks.evaluation.ablation import default_variants
    from waldo.config import preset

    for v in default_variants():
        if v.method in ("waldo", "sam6d") and v.overrides:
            cfg = preset(v.method).replace(**dict(v.overrides))  # raises on a contradictory combination
            assert all(str(cfg.pipeline.__dict__[k.split(".")[1]]) == str(val) for k, val in v.overrides)
    names = [v.name for v in default_variants()]
    assert "waldo without the refinement guard" in names and len(names) == len(set(names))


def test_record_evaluation_writes_into_a_weights_record(dataset_root, tmp_path):
    import json

    from tasks.evaluation.ablation import record_evaluation
    from waldo.errors import WeightsError

    results = run_ablation(dataset_root, [Variant("centroid", "examples.my_estimator:CentroidEstimator")], progress=False)
    record = tmp_path / "w.json"
    record.write_text(json.dumps({"format": "x", "config": {}, "meta": {"steps": 3}}))
    record_evaluation(record, results, "cmd", "tiny set")
    meta = json.loads(record.read_text())["meta"]
    assert meta["steps"] == 3 and meta["evaluation"]["dataset"] == "tiny set"
    assert meta["evaluation"]["results"][0]["variant"] == "centroid"
    assert meta["evaluation"]["results"][0]["uar"] == results[0]["uar"]
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    with pytest.raises(WeightsError, match="meta"):
        record_evaluation(bad, results, "cmd", "tiny set")


def test_parse_variant_reads_fields_as_yaml_scalars_and_rejects_malformed_text():
    from tasks.errors import TasksError
    from tasks.evaluation.ablation import parse_variant

    v = parse_variant("K16 N1=waldo:pipeline.hypotheses=16,pipeline.refine_steps=1,pipeline.pose_ranking=fit")
    assert v.name == "K16 N1" and v.method == "waldo" and v.group == "custom"
    assert v.overrides == (("pipeline.hypotheses", 16), ("pipeline.refine_steps", 1), ("pipeline.pose_ranking", "fit"))
    assert parse_variant("mine=examples.my_estimator:CentroidEstimator").overrides == ()
    for bad in ("no-method", "=waldo", "x=waldo:=3", "x=fpfh-icp:pipeline.hypotheses=2"):
        with pytest.raises(TasksError):
            parse_variant(bad)
