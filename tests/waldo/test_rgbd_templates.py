"""The rgbd-templates detector on a rendered table-top scene: support plane, proposals,
identification of the right object for each region, and the per-target match."""

import numpy as np
import pytest
from detection_scene import K, table_normal, table_only, table_scene

from waldo.detection import Detection, detect_image, mask_iou, match_target
from waldo.detection.proposals import ProposalSettings, fit_support_plane, oversegment, point_map_mm
from waldo.errors import ModelError, ObservationError
from waldo.templates import prepare_object_model


@pytest.fixture(scope="module")
def scene_and_models(tmp_path_factory):
    from sim_scenes.mesh_render import MeshRenderer

    cache = tmp_path_factory.mktemp("templates")
    with MeshRenderer() as renderer:
        scene = table_scene(renderer)
        models = {
            m.obj_id: prepare_object_model(m.mesh_mm, m.obj_id, renderer, diameter_mm=m.info.diameter_mm, cache_dir=cache,
                                           progress=False)
            for m in scene.models
        }
    return scene, models


def test_the_support_plane_is_the_table(scene_and_models):
    scene, _ = scene_and_models
    plane = fit_support_plane(point_map_mm(scene.frame.depth_m, K), ProposalSettings())
    assert plane is not None
    angle = np.degrees(np.arccos(np.clip(plane.normal @ table_normal(), -1, 1)))
    assert angle < 2.0
    assert plane.offset_mm == pytest.approx(-float(table_normal() @ np.array([0.0, 0.0, 600.0])), abs=3.0)


def test_the_foreground_is_the_objects_and_each_is_one_component(scene_and_models):
    scene, _ = scene_and_models
    seg = oversegment(scene.frame.rgb, scene.frame.depth_m, K)
    objects = scene.frame.segmentation >= 0
    assert mask_iou(seg.foreground, objects) > 0.9
    for inst in scene.frame.instances:
        components = np.unique(seg.component_of[seg.labels[inst.mask_visib & (seg.labels >= 0)]])
        best = max(mask_iou(np.isin(seg.labels, np.flatnonzero(seg.component_of == c)), inst.mask_visib) for c in components)
        assert best > 0.85, f"object {inst.obj_id}: best component IoU {best:.2f}"


def test_each_object_is_detected_with_its_own_mask(scene_and_models):
    scene, models = scene_and_models
    detections = detect_image(scene.frame.rgb, scene.frame.depth_m, K, models)
    assert detections == sorted(detections, key=lambda d: -d.score)
    for inst in scene.frame.instances:
        match = match_target(detections, inst.obj_id, inst.mask_visib)
        assert match.detection is not None and match.detection.rank == 0
        assert match.iou > 0.85, f"object {inst.obj_id}: IoU {match.iou:.2f}"
        x, y, w, h = match.detection.bbox_xywh
        rows, cols = np.nonzero(match.detection.mask)
        assert (x, y, w, h) == (cols.min(), rows.min(), cols.max() - cols.min() + 1, rows.max() - rows.min() + 1)
    # the two objects' primary detections are different regions
    primary = {d.obj_id: d for d in detections if d.rank == 0}
    assert mask_iou(primary[1].mask, primary[2].mask) == 0.0


def test_an_object_asked_for_alone_still_takes_its_own_region(scene_and_models):
    scene, models = scene_and_models
    detections = detect_image(scene.frame.rgb, scene.frame.depth_m, K, [models[2]])
    box = next(i for i in scene.frame.instances if i.obj_id == 2)
    can = next(i for i in scene.frame.instances if i.obj_id == 1)
    best = match_target(detections, 2, box.mask_visib)
    assert best.iou > 0.85
    # the can region, if reported as the box at all, scores below the box itself
    can_as_box = [d.score for d in detections if mask_iou(d.mask, can.mask_visib) > 0.5]
    assert all(s < best.detection.score for s in can_as_box)


def test_match_target_reports_not_detected_and_the_iou():
    mask = np.zeros((4, 5), dtype=bool)
    mask[1:3, 1:4] = True
    gt = np.zeros_like(mask)
    gt[1:3, 2:4] = True
    dets = [Detection(obj_id=3, score=0.4, mask=mask, bbox_xywh=(1, 1, 3, 2)),
            Detection(obj_id=3, score=0.2, mask=gt, bbox_xywh=(2, 1, 2, 2), rank=1)]
    missing = match_target(dets, 7, gt)
    assert missing.detection is None and missing.reason == "not_detected" and missing.iou == 0.0
    found = match_target(dets, 3, gt)
    assert found.detection is dets[0]  # the highest score, never the ground truth's choice
    assert found.iou == pytest.approx(4 / 6)


def test_bad_input_is_named(scene_and_models):
    scene, models = scene_and_models
    with pytest.raises(ModelError, match="no candidate objects"):
        detect_image(scene.frame.rgb, scene.frame.depth_m, K, [])
    with pytest.raises(ObservationError, match="no valid pixel"):
        detect_image(scene.frame.rgb, np.zeros_like(scene.frame.depth_m), K, models)
    bare = type(models[1])(**{**models[1].__dict__, "templates": (), "mesh_hash": "bare"})
    with pytest.raises(ModelError, match="no templates"):
        detect_image(scene.frame.rgb, scene.frame.depth_m, K, [bare])


def test_a_bare_table_gives_no_detection(scene_and_models):
    _, models = scene_and_models
    rgb, depth_m = table_only()
    assert not oversegment(rgb, depth_m, K).foreground.any()
    assert detect_image(rgb, depth_m, K, models) == []
