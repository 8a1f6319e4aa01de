"""WALDO-Bench tasks: gymnasium environments, BOP scoring, picking, sweeps.

Importing ``tasks`` registers the environments ``waldo/OccludedPose-v0``,
``waldo/OccludedPick-v0`` and ``waldo/Declutter-v0`` with gymnasium (entry points are import
strings, so this stays light: no mujoco, no torch until an environment is made).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

__all__ = ["POSE_ENV_ID", "PICK_ENV_ID", "DECLUTTER_ENV_ID", "register_envs"]

POSE_ENV_ID = "waldo/OccludedPose-v0"
PICK_ENV_ID = "waldo/OccludedPick-v0"
DECLUTTER_ENV_ID = "waldo/Declutter-v0"


def register_envs() -> None:
    """Register the environments with gymnasium (idempotent)."""
    from tasks.envs.checker import CHECKER_WRAPPER_SPEC

    registry = gym.envs.registration.registry
    # gymnasium's own checker breaks after a first reset that raises; ours replaces it
    checked: dict[str, Any] = {"disable_env_checker": True, "additional_wrappers": (CHECKER_WRAPPER_SPEC,)}
    if POSE_ENV_ID not in registry:
        gym.register(id=POSE_ENV_ID, entry_point="tasks.envs.pose_env:OccludedPoseEnv", **checked)
    if PICK_ENV_ID not in registry:
        gym.register(id=PICK_ENV_ID, entry_point="tasks.envs.pick_env:OccludedPickEnv", **checked)
    if DECLUTTER_ENV_ID not in registry:
        gym.register(id=DECLUTTER_ENV_ID, entry_point="tasks.envs.declutter_env:DeclutterEnv", **checked)


register_envs()
