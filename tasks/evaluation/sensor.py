"""What the estimator sees of a rendered frame: depth noise and mask quality at a factor level.

One place turns the sweeps' and the environments' sensor factors into an observation, so that
``waldo-bench sweep --depth-noise 1 --mask-noise 0.5`` and ``env.reset(options={"depth_noise": 1,
"mask_noise": 0.5})`` hand an estimator the same pixels for the same scene.

* ``depth_noise``: 0 = exact rendered depth; 1 = ``sim_scenes.depth_noise.DepthNoiseModel``'s
  default sensor; other levels scale its noise and dropout linearly (``DepthNoiseModel.at_level``).
* ``mask_noise``: 0 = the ground-truth visible mask; s > 0 = ``waldo.augment.corrupt_mask`` at
  severity s (the paper's corruptions standing in for an imperfect detector), in [0, 1].
* ``masks``: where the target's mask comes from: ``gt`` (the visible mask, with ``mask_noise``)
  or ``detector`` (the best ``rgbd-templates`` detection of the target's object in the sensed
  RGB-D image, ``waldo.detection``; the sweep runs it, ``apply_sensor`` leaves the mask to it).

Randomness: each factor draws from its own stream seeded by the scene seed alone, the same at
every level, so two levels of one scene differ by the level only (common random numbers: the
paired differences of a sweep are as tight as they can be).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tasks.errors import TasksError

__all__ = ["SensorFactors", "apply_sensor", "DEPTH_STREAM", "MASK_STREAM", "MASK_SOURCES"]

#: Where a target's mask comes from.
MASK_SOURCES = ("gt", "detector")

#: Stream ids mixed with the scene seed: the noise never shares a generator with the scene.
DEPTH_STREAM = 0xD1
MASK_STREAM = 0x3A5C


@dataclass(frozen=True)
class SensorFactors:
    """Sensor factor levels: ``depth_noise`` >= 0 (scale of the default noise model) and
    ``mask_noise`` in [0, 1] (mask corruption severity)."""

    depth_noise: float = 0.0
    mask_noise: float = 0.0
    masks: str = "gt"

    def __post_init__(self) -> None:
        if self.masks not in MASK_SOURCES:
            raise TasksError(f"masks={self.masks!r}: choose one of {list(MASK_SOURCES)}")
        try:
            dn, mn = float(self.depth_noise), float(self.mask_noise)
        except (TypeError, ValueError) as exc:
            raise TasksError(
                f"sensor factors depth_noise={self.depth_noise!r}, mask_noise={self.mask_noise!r}: expected numbers"
            ) from exc
        if not (math.isfinite(dn) and dn >= 0):
            raise TasksError(f"depth_noise={self.depth_noise!r}: expected a level >= 0 (0 = exact depth, 1 = the default sensor)")
        if not (math.isfinite(mn) and 0.0 <= mn <= 1.0):
            raise TasksError(f"mask_noise={self.mask_noise!r}: expected a severity in [0, 1] (0 = ground-truth mask)")
        if mn > 0 and self.masks != "gt":
            raise TasksError(f"mask_noise={mn} corrupts the ground-truth mask; it does not combine with masks={self.masks!r}")
        object.__setattr__(self, "depth_noise", dn)
        object.__setattr__(self, "mask_noise", mn)


def apply_sensor(
    depth_m: np.ndarray, mask: np.ndarray, factors: SensorFactors, scene_seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """(depth_m float32 (H, W), mask bool (H, W)) as the sensor at ``factors`` delivers them.

    ``depth_m``: exact z-depth in metres (0 = no reading); ``mask``: the target's visible mask.
    Inputs are never modified; level 0 of a factor returns that input unchanged (as a copy).
    """
    from sim_scenes.depth_noise import DepthNoiseModel, apply_depth_noise
    from waldo.augment import corrupt_mask

    depth = np.asarray(depth_m, dtype=np.float32)
    visible = np.asarray(mask, dtype=bool)
    if depth.shape != visible.shape:
        raise TasksError(f"depth {depth.shape} and mask {visible.shape} differ in shape; pass one frame's images")
    if factors.depth_noise > 0:
        model = DepthNoiseModel().at_level(factors.depth_noise)
        depth = apply_depth_noise(depth, model, np.random.default_rng([int(scene_seed), DEPTH_STREAM]))
    else:
        depth = depth.copy()
    if factors.mask_noise > 0:
        visible = corrupt_mask(visible, np.random.default_rng([int(scene_seed), MASK_STREAM]), factors.mask_noise)
    else:
        visible = visible.copy()
    return depth, visible
