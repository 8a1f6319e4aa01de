"""Errors raised by sim_scenes. Every message names what was received, what was expected, and the fix."""

from __future__ import annotations

__all__ = [
    "SimScenesError",
    "UnknownObjectError",
    "UnknownSplitError",
    "MeshError",
    "OcclusionRequestError",
    "BopFormatError",
    "RenderError",
    "PickSceneError",
    "gl_context_error",
]


class SimScenesError(Exception):
    """Base class of every error sim_scenes raises on bad input."""


class UnknownObjectError(SimScenesError, KeyError):
    """An object name or id that is not in the object library."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class UnknownSplitError(SimScenesError, ValueError):
    """An object split other than "train", "val" or "test"."""


class MeshError(SimScenesError, ValueError):
    """A mesh file that is missing, empty, degenerate, or of an implausible size for its unit."""


class OcclusionRequestError(SimScenesError, ValueError):
    """A visibility band that is malformed or could not be met within the allowed tries."""


class BopFormatError(SimScenesError, ValueError):
    """A BOP dataset file that is missing or does not follow the format."""


class RenderError(SimScenesError, ValueError):
    """A render request MuJoCo cannot honour: bad intrinsics (fx != fy), pose, or image size."""


class PickSceneError(SimScenesError, ValueError):
    """A pick scene that cannot be built: no objects, an unknown robot, or an unsupported collision part."""


def gl_context_error(exc: BaseException) -> RenderError:
    """The error for an OpenGL context MuJoCo could not create (e.g. an inherited ``MUJOCO_GL=glfw``
    on a machine without a display), naming the backends that work headless."""
    import os

    backend = os.environ.get("MUJOCO_GL", "")
    return RenderError(
        f"MuJoCo could not create an OpenGL context with MUJOCO_GL={backend!r} ({type(exc).__name__}: {exc}). "
        "Headless rendering needs MUJOCO_GL=egl (GPU or Mesa EGL) or MUJOCO_GL=osmesa (software), set before "
        "Python starts, e.g. `MUJOCO_GL=egl waldo-bench ...`"
    )
