"""The training world (tasks.training): the object splits where training and its learning diagnostics meet them."""

import numpy as np
import pytest

from sim_scenes.errors import SimScenesError
from sim_scenes.objects import TEST_OBJECTS, VALIDATION_OBJECTS, ObjectLibrary
from tasks.training import VALIDATION_SEEDS, VALIDATION_SPLITS, SimTrainingWorld, make_sim_world


def test_training_refuses_validation_and_test_objects(tmp_path):
    for name, split in (("077_rubiks_cube", "val"), ("libero_mug", "val"), ("025_mug", "test")):
        with pytest.raises(SimScenesError, match=rf"{name} \({split}\) belong to the validation split .* must not be trained on"):
            SimTrainingWorld(0, tmp_path, n_procedural=0, objects=("011_banana", name))
    world = SimTrainingWorld(0, tmp_path, n_procedural=0)
    assert world.library.names() == ObjectLibrary.default().names(split="train")  # the training world as before
    assert not set(world.library.names()) & (VALIDATION_OBJECTS | TEST_OBJECTS)


def test_the_unseen_diagnostics_are_drawn_from_validation_objects_only(tmp_path):
    assert VALIDATION_SPLITS["unseen"] == "val"
    world = make_sim_world(VALIDATION_SEEDS["unseen"], str(tmp_path), 40, 64, 48, ("011_banana",), split="val")
    val = ObjectLibrary.default(validation=True).names(split="val")
    assert world.library.names() == val  # no procedural shapes, no training objects, whatever was asked
    frame = world.frame(0)
    assert {inst.name for inst in frame.instances} <= set(VALIDATION_OBJECTS)  # targets, clutter and occluders
    recorded = SimTrainingWorld(0, tmp_path, n_procedural=0).describe()["validation_sets"]
    assert recorded == {
        "seen": {"split": "train", "world_seed": VALIDATION_SEEDS["seen"]},
        "unseen": {"split": "val", "world_seed": VALIDATION_SEEDS["unseen"], "objects": val},
    }


def test_the_sensor_options_corrupt_depth_and_masks_and_leave_the_ground_truth_exact(tmp_path):
    objects = ("011_banana", "019_pitcher_base")
    exact = SimTrainingWorld(0, tmp_path, n_procedural=0, width=96, height=72, objects=objects)
    noisy = SimTrainingWorld(0, tmp_path, n_procedural=0, width=96, height=72, objects=objects,
                             depth_noise_max=1.5, mask_noise_max=1.0)
    changed_depth = changed_mask = 0
    for index in range(4):
        a, b = exact.frame(index), noisy.frame(index)
        assert np.array_equal(a.rgb, b.rgb)  # the same scene, only the sensor differs
        changed_depth += not np.array_equal(a.depth_m, b.depth_m)
        for x, y in zip(a.instances, b.instances, strict=True):
            assert np.array_equal(x.R_cam_obj, y.R_cam_obj) and x.visib_fract == y.visib_fract
            changed_mask += not np.array_equal(x.mask_visib, y.mask_visib)
        again = noisy.frame(index)  # a pure function of (seed, index)
        assert np.array_equal(again.depth_m, b.depth_m)
        assert all(np.array_equal(x.mask_visib, y.mask_visib) for x, y in zip(again.instances, b.instances, strict=True))
    assert changed_depth >= 3 and changed_mask >= 1
    assert noisy.describe()["sensor"] == {"depth_noise_max": 1.5, "mask_noise_max": 1.0, "detector_share": 0.0}
    with pytest.raises(ValueError, match="mask_noise_max"):
        SimTrainingWorld(0, tmp_path, n_procedural=0, objects=objects, mask_noise_max=2.0)


@pytest.mark.slow  # the detector's object signatures: ~10-40 s with the machine's load
def test_a_share_of_frames_takes_its_masks_from_the_detector(tmp_path):
    from waldo.detection import detect_image, match_target

    objects = ("011_banana", "019_pitcher_base")
    exact = SimTrainingWorld(0, tmp_path, n_procedural=0, width=160, height=120, objects=objects)
    detected = SimTrainingWorld(0, tmp_path, n_procedural=0, width=160, height=120, objects=objects, detector_share=1.0)
    frame, sensed = exact.frame(1), detected.frame(1)
    assert np.array_equal(frame.depth_m, sensed.depth_m)  # no depth noise asked for
    ids = [int(i.obj_id) for i in frame.instances]
    models = {i: exact.object_model(i) for i in sorted(set(ids))}
    detections = detect_image(frame.rgb, frame.depth_m, frame.K, models, {i: ids.count(i) for i in set(ids)})
    for gt, inst in zip(frame.instances, sensed.instances, strict=True):
        match = match_target(detections, int(gt.obj_id))
        expected = gt.mask_visib if match.detection is None else match.detection.mask
        assert np.array_equal(inst.mask_visib, expected)  # the sweeps' choice: the object's best detection
        assert inst.visib_fract == gt.visib_fract and np.array_equal(inst.R_cam_obj, gt.R_cam_obj)
    assert any(not np.array_equal(a.mask_visib, b.mask_visib) for a, b in zip(frame.instances, sensed.instances, strict=True))
    with pytest.raises(ValueError, match="detector_share"):
        SimTrainingWorld(0, tmp_path, n_procedural=0, objects=objects, detector_share=1.5)
