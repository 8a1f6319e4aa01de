"""A user's own grasp planner: the built-in model-free one, keeping only top-down approaches.

A planner is any object with ``plan(request) -> list[Grasp]`` (or a class building one with no
arguments, or a function of the request): ``request`` is a ``tasks.grasping.planners.GraspRequest`` (RGB-D,
K, the camera pose in the world, the table height, optionally the target's mask, a pose estimate
and its model), the grasps come back best first in the OpenCV camera frame, mm, in the project's
grasp frame (``tasks.grasping.candidates``: +z approach, +x closing axis). What it returns is checked
(``tasks.grasping.planners.run_planner``): NaN, metres, an empty list or a wrong type is a miss with its
reason, never a crash::

    waldo-bench sweep --pick --grasp-planner examples.my_planner:TopDownAntipodal --out runs/mine
    waldo-bench declutter --planner examples.my_planner:TopDownAntipodal --layout pile --out runs/mine-pile
"""

from __future__ import annotations

import numpy as np

from tasks.grasping.antipodal import AntipodalPlanner
from tasks.grasping.candidates import Grasp
from tasks.grasping.planners import GraspRequest


class TopDownAntipodal:
    name = "top-down antipodal"

    def __init__(self) -> None:
        self.inner = AntipodalPlanner()
        self.last_reason = ""

    def plan(self, request: GraspRequest) -> list[Grasp]:
        grasps = self.inner.plan(request)
        up = request.up_cam  # the world's up direction in the camera frame
        # keep grasps that come from above (approach axis within 60 degrees of straight down)
        kept = [g for g in grasps if float(np.asarray(g.R_cam_grasp)[:, 2] @ up) < -0.5]
        self.last_reason = "" if kept else (self.inner.last_reason or "no grasp approaches from above")
        return kept
