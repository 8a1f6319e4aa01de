"""Instance detection without ground truth: ``rgbd-templates`` (class-agnostic RGB-D proposals
identified against each object's rendered templates; no training, no download).

Per image: ``detect_image(rgb, depth_m, K, object_models) -> list[Detection]`` (or
``detect_scene_objects`` with the scene's own objects as the candidates); per target:
``match_target(detections, obj_id, gt_mask) -> TargetMatch`` (best detection of the object and
its IoU with the ground-truth visible mask).
"""

from waldo.detection.detector import (
    DETECTOR_METHODS,
    Detection,
    DetectionTimings,
    DetectorSettings,
    ImageDetections,
    RgbdTemplateDetector,
    TargetMatch,
    detect_image,
    detect_scene_objects,
    mask_iou,
    match_target,
)
from waldo.detection.identify import IdentifySettings
from waldo.detection.proposals import ProposalSettings

__all__ = [
    "DETECTOR_METHODS",
    "Detection",
    "DetectionTimings",
    "DetectorSettings",
    "IdentifySettings",
    "ImageDetections",
    "ProposalSettings",
    "RgbdTemplateDetector",
    "TargetMatch",
    "detect_image",
    "detect_scene_objects",
    "mask_iou",
    "match_target",
]
