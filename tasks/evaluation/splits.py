"""Which object split a dataset's targets come from, and the warning for selection on the test split.

Methods, inference switches, thresholds and checkpoints are chosen on the validation split
(``waldo-bench scenes --split val``); the test split is read once, for the published numbers
(``sim_scenes.objects``, "Split"). Commands and probes that select or tune call
``warn_if_test_targets(dataset)`` before reading a dataset.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

__all__ = ["targets_in_test_split", "warn_if_test_targets"]

log = logging.getLogger(__name__)

#: Target lists read, in order: the images' occlusion targets (what ``ablate`` and the probes
#: score), else BOP19's (datasets not made by ``waldo-bench scenes``).
_TARGET_PRESETS = ("occlusion", "bop19")


def targets_in_test_split(dataset_dir: str | os.PathLike[str]) -> list[str]:
    """Names of the built-in test-split objects (``TEST_OBJECTS``) among a BOP dataset's targets,
    sorted; empty when there are none or the dataset names no models (``models/models_names.json``,
    written by ``waldo-bench scenes``). Custom meshes count as no split."""
    from sim_scenes.bop import TARGET_PRESETS, BopDataset
    from sim_scenes.objects import TEST_OBJECTS

    root = Path(dataset_dir)
    dataset = BopDataset(root)
    names = {obj_id: info.name for obj_id, info in dataset.models_info.items()}
    for preset in _TARGET_PRESETS:
        if (root / TARGET_PRESETS[preset]).is_file():
            target_ids = {t.obj_id for t in dataset.targets(preset)}
            return sorted({names.get(i, "") for i in target_ids} & TEST_OBJECTS)
    return []


def warn_if_test_targets(dataset_dir: str | os.PathLike[str]) -> list[str]:
    """Log a warning naming the test-split objects among the dataset's targets (see
    ``targets_in_test_split``), which it returns: selection and tuning belong on the val split."""
    found = targets_in_test_split(dataset_dir)
    if found:
        log.warning(
            "%s's targets include test-split objects (%s): selection and tuning belong on the validation "
            "split (waldo-bench scenes --split val ...)",
            dataset_dir, ", ".join(found),
        )
    return found
