"""Entity layout, colours and the default blueprint of the sweep recordings (``tasks.recording.sweep``).

3D content is in metres in the world frame (z up) and never below the ``Pinhole``: the
viewer cannot draw 3D archetypes under a pinhole projection.

* ``/world/camera`` — camera pose (``Transform3D``, OpenCV axes).
* ``/world/camera/image`` — ``Pinhole``; below it ``rgb``, ``depth``, ``segmentation``.
* ``/world/ground_truth/<model>`` — each object model once (static ``Mesh3D`` with normals),
  placed per step by ``InstancePoses3D``.
* ``/world/<method>/estimate/<model>`` — the same per method; ``/world/<method>/observation``
  (points coloured by background probability), ``/world/<method>/hypotheses``,
  ``/world/<method>/gripper_path`` (the wrist's executed path), ``/world/<method>/grasp`` (a
  gripper glyph of boxes at the executed grasp, under its own ``Transform3D``).
* ``/world/scene/points`` — the RGB-D cloud of the whole image (coloured, subsampled);
  ``/world/scene/objects/<model>`` — every other object at its ground-truth pose (static decimated
  ``Mesh3D``, translucent grey, placed per step); ``/world/scene/table`` — the table (a box).
* ``/label`` — a markdown document per scene: instance, object, visibility, every method's
  errors, correctness and pick outcome.
* ``/metrics/visibility``, ``/metrics/correctness/<method>``, ``/metrics/pick/<method>`` —
  per-instance scalars on the ``instance`` timeline (one step per scene, in plan order).
* ``/deciles/<metric>/<method>`` — static bar charts over the visibility deciles.

Declutter recordings (``tasks.recording.declutter``) share the camera, ``/world/scene`` (there
``objects/<model>`` are every object on the table, each in its ``object_rgb``), ``/label`` and
``/metrics`` (``visibility/<object>``, ``grasp_success``); the executed grasp is under
``/world/planner``; timelines ``grasp`` (one step per grasp of the run) and ``episode``.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

__all__ = [
    "CAMERA",
    "CLOUD",
    "DECILES",
    "DEPTH",
    "GRASP",
    "GRASP_PATH",
    "GROUND_TRUTH",
    "GT_RGBA",
    "IMAGE",
    "LABEL",
    "METRICS",
    "OBJECTS",
    "PLANNER",
    "RGB",
    "SCENE",
    "SEGMENTATION",
    "TABLE",
    "WORLD",
    "declutter_blueprint",
    "default_blueprint",
    "eye_near",
    "gripper_rgb",
    "method_part",
    "method_path",
    "method_rgb",
    "object_rgb",
]

WORLD = "/world"
CAMERA = "/world/camera"
IMAGE = "/world/camera/image"
RGB = f"{IMAGE}/rgb"
DEPTH = f"{IMAGE}/depth"
SEGMENTATION = f"{IMAGE}/segmentation"
GROUND_TRUTH = "/world/ground_truth"
SCENE = "/world/scene"
CLOUD = f"{SCENE}/points"
OBJECTS = f"{SCENE}/objects"
TABLE = f"{SCENE}/table"
PLANNER = "/world/planner"
#: Below a method's (or a declutter step's) root: the gripper glyph and its TCP's waypoints.
GRASP = "grasp"
GRASP_PATH = "grasp_path"
LABEL = "/label"
METRICS = "/metrics"
DECILES = "/deciles"

_RESERVED = {"camera", "ground_truth", "scene", "planner"}

GT_RGBA = (30, 170, 60, 150)
# Fixed per built-in method; others get a palette entry chosen by a stable hash of the name.
_METHOD_RGB = {
    "waldo": (230, 85, 13),
    "sam6d": (31, 119, 180),
    "vit-ransac": (148, 103, 189),
    "fpfh-icp": (214, 39, 140),
    "waldo-icp": (140, 45, 4),  # waldo's orange, darker: the same estimator plus ICP
    "waldo-nonet": (253, 174, 107),  # waldo's orange, lighter: the estimator without its network
    "waldo-noprior": (166, 54, 3),  # waldo's orange, deeper: the network without the prior
}
_PALETTE = [(140, 86, 75), (188, 189, 34), (23, 190, 207), (127, 127, 127), (255, 187, 120), (152, 78, 163)]


def method_rgb(method: str) -> tuple[int, int, int]:
    """The method's colour, the same in every recording."""
    return _METHOD_RGB.get(method, _PALETTE[zlib.crc32(method.encode("utf-8")) % len(_PALETTE)])


def gripper_rgb(method: str) -> tuple[int, int, int]:
    """The gripper path: the method's colour darkened, so it shows on a light background too."""
    r, g, b = method_rgb(method)
    return (int(r * 0.55), int(g * 0.55), int(b * 0.55))


#: Muted hues for the objects of a declutter scene: no green or red (the grasp's outcome colours)
#: and none near the viewer's error red, which scripts/check_viewer.sh looks for.
_OBJECT_PALETTE = [(78, 121, 167), (242, 142, 43), (118, 183, 178), (176, 122, 161), (237, 201, 72),
                   (156, 117, 95), (255, 190, 120), (90, 90, 150), (186, 176, 172), (140, 140, 200)]


def object_rgb(name: str) -> tuple[int, int, int]:
    """An object's colour in declutter recordings (mesh and visibility curve), the same in every run."""
    return _OBJECT_PALETTE[zlib.crc32(name.encode("utf-8")) % len(_OBJECT_PALETTE)]


def method_part(method: str) -> str:
    """The method's name as one entity path part (plug-in names hold ``.`` and ``:``)."""
    part = rr.escape_entity_path_part(method)
    return f"{part}_method" if method in _RESERVED else part


def method_path(method: str) -> str:
    """``/world/<method>``."""
    return f"{WORLD}/{method_part(method)}"


def eye_near(target_m: Sequence[float] | np.ndarray, camera_m: Sequence[float] | np.ndarray, radius_m: float) -> rrb.EyeControls3D:
    """A 3D eye about five object radii from the target, from the camera's side but 35 degrees
    around it (so that depth errors show), z up."""
    target = np.asarray(target_m, dtype=np.float64)
    offset = np.asarray(camera_m, dtype=np.float64) - target
    offset *= min(1.0, max(5.0 * radius_m, 0.2) / max(float(np.linalg.norm(offset)), 1e-6))
    a = np.deg2rad(35.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return rrb.EyeControls3D(position=(target + rot @ offset).tolist(), look_target=target.tolist(), eye_up=[0.0, 0.0, 1.0])


def _scene_tab(name: str, three_d: str, series: str, eye: rrb.EyeControls3D | None) -> rrb.Horizontal:
    """3D scene without the depth image, per-step scalars, the label, RGB with segmentation at low
    opacity, and depth."""
    return rrb.Horizontal(
        rrb.Vertical(
            rrb.Spatial3DView(
                name=three_d,
                origin=WORLD,
                # the depth image would be back-projected once more, at full resolution, beside the subsampled cloud
                contents=[f"+ {WORLD}/**", f"- {DEPTH}", f"- {SEGMENTATION}"],
                eye_controls=eye,
            ),
            rrb.TimeSeriesView(name=series, origin=METRICS),
            row_shares=[3, 1],
        ),
        rrb.Vertical(
            rrb.TextDocumentView(name="label", origin=LABEL),
            rrb.Spatial2DView(
                name="RGB + segmentation",
                origin=IMAGE,
                contents=[RGB, SEGMENTATION],
                overrides={SEGMENTATION: rr.SegmentationImage.from_fields(opacity=0.25)},
            ),
            rrb.Spatial2DView(name="depth", origin=IMAGE, contents=[DEPTH]),
            row_shares=[2, 2, 2],
        ),
        column_shares=[3, 2],
        name=name,
    )


def default_blueprint(eye: rrb.EyeControls3D | None = None) -> rrb.Blueprint:
    """Tab "instances": the scene (``_scene_tab``); tab "per decile": bar charts that do not
    depend on the selected time. ``eye``: where the 3D view starts (default: rerun's, the whole scene)."""
    scene = _scene_tab("instances", "3D: ground truth (green), estimates, observations, other objects (grey)",
                       "per instance: visibility, correctness, pick", eye)
    deciles = rrb.Vertical(
        rrb.BarChartView(name="AR per visibility decile (x: % visible)", origin=f"{DECILES}/ar"),
        rrb.BarChartView(name="pick success per visibility decile (x: % visible)", origin=f"{DECILES}/pick"),
        name="per decile",
    )
    return rrb.Blueprint(
        rrb.Tabs(scene, deciles, active_tab=0),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="instance"),
    )


def declutter_blueprint(eye: rrb.EyeControls3D | None = None) -> rrb.Blueprint:
    """One tab, "grasps": the scene (``_scene_tab``) on the ``grasp`` timeline."""
    scene = _scene_tab("grasps", "3D: objects on the table, the executed grasp (green: held, red: failed)",
                       "per grasp: each object's visible fraction, grasp success", eye)
    return rrb.Blueprint(
        rrb.Tabs(scene, active_tab=0),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="grasp"),
    )
