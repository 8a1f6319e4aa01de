"""The training world (tasks.training): the object splits where training and its learning diagnostics meet them."""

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
