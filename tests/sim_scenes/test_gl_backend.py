"""An inherited MUJOCO_GL that cannot render headless is named with the backends that can."""

import os
import subprocess
import sys

SCRIPT = """
import numpy as np, trimesh
from sim_scenes.errors import RenderError
from sim_scenes.mesh_render import MeshRenderer
K = np.array([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])
try:
    MeshRenderer().render(trimesh.creation.box(extents=(50, 50, 50)), K, np.eye(3), np.array([0, 0, 400.0]), 64, 64)
except RenderError as exc:
    print("RenderError:", exc)
"""


def test_glfw_without_a_display_says_to_use_egl_or_osmesa():
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["MUJOCO_GL"] = "glfw"
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=120)
    assert "RenderError:" in proc.stdout, proc.stdout + proc.stderr
    assert "MUJOCO_GL='glfw'" in proc.stdout and "MUJOCO_GL=egl" in proc.stdout and "osmesa" in proc.stdout
