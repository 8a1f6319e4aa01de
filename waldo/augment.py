"""Moved: the training augmentations to ``waldo.train.augment``, the mask-noise model to
``waldo.mask_noise``. This name stays only until the harness's imports follow."""

from waldo.mask_noise import corrupt_mask
from waldo.train.augment import AugmentConfig

__all__ = ["AugmentConfig", "corrupt_mask"]
