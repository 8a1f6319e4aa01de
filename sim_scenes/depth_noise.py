"""A depth-sensor noise model for rendered z-depth: axial noise, edge dropout, random holes.

The model follows the usual structured-light / ToF picture (Nguyen et al. 2012, "Modeling
Kinect sensor noise"): axial noise with standard deviation ``a + b * (z - c)^2`` metres,
missing measurements where the depth jumps (object boundaries, where real sensors see
mixed pixels or shadowed projector patterns), and missing blobs (specular or dark patches),
plus sparse single-pixel dropouts and a working range outside which nothing is measured.

How the defaults compare with published measurements (z = distance along the optical axis):

| quantity | 0.5 m | 1.0 m | 1.5 m | source |
|---|---|---|---|---|
| axial sigma, this model's default (level 1) | 1.2 mm | 1.9 mm | 3.5 mm | |
| Kinect v1, sigma_z = 1.2 mm + 1.9 mm/m^2 (z - 0.4 m)^2 | 1.2 mm | 1.9 mm | 3.5 mm | Nguyen, Izadi, Lovell 2012 (3DIMPVT), 10-60 deg incidence |
| Kinect v1, quadratic fit to 4 cm at 5 m | 0.4 mm | 1.6 mm | 3.6 mm | Khoshelham, Elberink 2012 (Sensors 12(2)) |
| RealSense D435, RMS = z^2 x 0.08 px / (f 675 px x 50 mm) | 0.6 mm | 2.4 mm | 5.3 mm | Intel D400 tuning white paper (Grunnet-Jepsen et al.), 1280x720 |

So level 1 is a Kinect-v1 / good active-stereo sensor at tabletop range, and level 1.5-2
approaches a D435 at 1-1.5 m. Depth edges: a structured-light sensor loses a shadow band of
``f B (1/z_near - 1/z_far)`` pixels beside an occluding edge, about 5 px for a 10 cm step at 1 m
on a Kinect v1 (f 580 px, B 75 mm). The first default (a 1 px widening: a band of ~4 px at 60 %
dropout, ~2.4 px lost on average) was half of that; ``edge_width_px`` is now 2 (a ~6 px band,
~3.6 px lost on average, on both sides of the edge where real shadows fall on one).

Invalid pixels are 0. The model is off by default; when off, ``apply_depth_noise`` returns
the depth unchanged and draws nothing from the generator, so switching it off never shifts
the random stream of whoever shares the generator.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import cv2
import numpy as np

from sim_scenes.errors import SimScenesError

__all__ = ["DepthNoiseModel", "DepthNoiseError", "apply_depth_noise", "axial_sigma_m"]


class DepthNoiseError(SimScenesError, ValueError):
    """A depth-noise setting or a depth image that the noise model cannot use."""


@dataclass(frozen=True)
class DepthNoiseModel:
    """Parameters of the depth noise (all lengths in metres, sizes in pixels).

    Defaults are a Kinect-v1-like sensor. ``enabled=False`` (the default) makes the model
    the identity.

    Attributes:
        enabled: apply any noise at all.
        sigma_base_m: ``a`` in ``sigma_z = a + b * (z - c)^2``.
        sigma_quad_per_m: ``b`` (1/m) in the same formula.
        sigma_offset_m: ``c``, the distance where the noise is smallest.
        edge_jump_m: a pixel is a depth edge when a 4-neighbour differs by more than
            ``edge_jump_m * z`` (relative, so far edges are found as reliably as near ones).
        edge_width_px: edges are widened by this many pixels before dropout.
        edge_dropout_prob: probability that an edge pixel reads invalid.
        holes_per_image: mean of the Poisson number of elliptical holes per image.
        hole_radius_px: (min, max) semi-axis length of a hole, uniform.
        pixel_dropout_prob: probability that any pixel reads invalid on its own.
        min_range_m / max_range_m: the sensor's working range; outside it reads invalid.
    """

    enabled: bool = False
    sigma_base_m: float = 0.0012
    sigma_quad_per_m: float = 0.0019
    sigma_offset_m: float = 0.4
    edge_jump_m: float = 0.03
    edge_width_px: int = 2  # a 10 cm step at 1 m shadows ~5 px on a Kinect v1: see the module docs
    edge_dropout_prob: float = 0.6
    holes_per_image: float = 4.0
    hole_radius_px: tuple[float, float] = (2.0, 10.0)
    pixel_dropout_prob: float = 0.002
    min_range_m: float = 0.2
    max_range_m: float = 6.0

    def __post_init__(self) -> None:
        for name in ("sigma_base_m", "sigma_quad_per_m", "sigma_offset_m", "edge_jump_m", "holes_per_image"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise DepthNoiseError(f"DepthNoiseModel.{name}={value!r}: expected a finite value >= 0")
        for name in ("edge_dropout_prob", "pixel_dropout_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise DepthNoiseError(f"DepthNoiseModel.{name}={value!r}: a probability must lie in [0, 1]")
        if not (isinstance(self.edge_width_px, int) and self.edge_width_px >= 0):
            raise DepthNoiseError(f"DepthNoiseModel.edge_width_px={self.edge_width_px!r}: expected an int >= 0")
        lo, hi = self.hole_radius_px
        if not 0 < lo <= hi:
            raise DepthNoiseError(
                f"DepthNoiseModel.hole_radius_px={self.hole_radius_px!r}: expected (min, max) with 0 < min <= max"
            )
        if not 0 <= self.min_range_m < self.max_range_m:
            raise DepthNoiseError(
                f"DepthNoiseModel range [{self.min_range_m}, {self.max_range_m}] m: expected 0 <= min < max"
            )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict of every parameter (tuples become lists)."""
        out = asdict(self)
        out["hole_radius_px"] = list(self.hole_radius_px)
        return out

    def at_level(self, level: float) -> DepthNoiseModel:
        """This model with its noise scaled linearly by ``level`` (the sweeps' ``--depth-noise``).

        Level 0 is exact depth (``enabled=False``); level 1 is this model, switched on. Other
        levels multiply the axial noise (``sigma_base_m``, ``sigma_quad_per_m``), the dropout
        probabilities (``edge_dropout_prob``, ``pixel_dropout_prob``, clipped at 1) and the mean
        number of holes (``holes_per_image``) by ``level``; the geometry of the model (noise
        minimum ``sigma_offset_m``, edge test, hole sizes, working range) stays as it is.
        """
        if not (math.isfinite(level) and level >= 0):
            raise DepthNoiseError(f"depth-noise level {level!r}: expected a finite value >= 0 (0 = exact depth, 1 = the default sensor)")
        if level == 0:
            return replace(self, enabled=False)
        return replace(
            self,
            enabled=True,
            sigma_base_m=self.sigma_base_m * level,
            sigma_quad_per_m=self.sigma_quad_per_m * level,
            edge_dropout_prob=min(1.0, self.edge_dropout_prob * level),
            pixel_dropout_prob=min(1.0, self.pixel_dropout_prob * level),
            holes_per_image=self.holes_per_image * level,
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DepthNoiseModel:
        """Inverse of ``to_dict``; unknown keys are an error (a typo must not be silently ignored)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise DepthNoiseError(f"DepthNoiseModel: unknown keys {unknown}; known keys are {sorted(known)}")
        kwargs = dict(data)
        if "hole_radius_px" in kwargs:
            kwargs["hole_radius_px"] = tuple(float(v) for v in kwargs["hole_radius_px"])
        return cls(**kwargs)


def axial_sigma_m(depth_m: np.ndarray, model: DepthNoiseModel) -> np.ndarray:
    """Axial noise standard deviation (metres) at each depth (same shape as ``depth_m``)."""
    z = np.asarray(depth_m, dtype=np.float64)
    return model.sigma_base_m + model.sigma_quad_per_m * (z - model.sigma_offset_m) ** 2


def _depth_edges(depth_m: np.ndarray, valid: np.ndarray, jump_m: float) -> np.ndarray:
    """(H, W) bool: pixels next to a depth discontinuity or next to an invalid pixel."""
    z = np.where(valid, depth_m, 0.0)
    edges = np.zeros(depth_m.shape, dtype=bool)
    # Compare each pixel with its right and lower neighbour and mark both sides of a jump.
    for axis in (0, 1):
        a = np.take(z, np.arange(z.shape[axis] - 1), axis=axis)
        b = np.take(z, np.arange(1, z.shape[axis]), axis=axis)
        va = np.take(valid, np.arange(z.shape[axis] - 1), axis=axis)
        vb = np.take(valid, np.arange(1, z.shape[axis]), axis=axis)
        jump = (np.abs(a - b) > jump_m * np.maximum(a, b)) | (va != vb)
        if axis == 0:
            edges[:-1, :] |= jump
            edges[1:, :] |= jump
        else:
            edges[:, :-1] |= jump
            edges[:, 1:] |= jump
    return edges & valid


def _hole_mask(shape: tuple[int, int], model: DepthNoiseModel, rng: np.random.Generator) -> np.ndarray:
    """(H, W) bool mask of random filled ellipses."""
    height, width = shape
    holes = np.zeros(shape, dtype=np.uint8)
    count = int(rng.poisson(model.holes_per_image))
    lo, hi = model.hole_radius_px
    for _ in range(count):
        cx, cy = rng.uniform(0, width), rng.uniform(0, height)
        ax, ay = rng.uniform(lo, hi, size=2)
        angle = rng.uniform(0.0, 180.0)
        cv2.ellipse(
            holes, (int(cx), int(cy)), (max(1, round(ax)), max(1, round(ay))), angle, 0.0, 360.0, 1, thickness=-1
        )
    return holes.astype(bool)


def apply_depth_noise(depth_m: np.ndarray, model: DepthNoiseModel, rng: np.random.Generator) -> np.ndarray:
    """Return a noisy copy of a z-depth image.

    Args:
        depth_m: (H, W) float z-depth in metres; 0 or non-finite marks an invalid pixel.
        model: the noise parameters; with ``model.enabled`` False the input comes back
            unchanged (as a float32 copy) and ``rng`` is not used.
        rng: the only source of randomness; the same generator state gives the same output.

    Returns:
        (H, W) float32 depth in metres with invalid pixels set to 0.
    """
    depth = np.asarray(depth_m)
    if depth.ndim != 2:
        raise DepthNoiseError(f"apply_depth_noise: depth_m has shape {depth.shape}; expected (H, W)")
    if not isinstance(rng, np.random.Generator):
        raise DepthNoiseError(
            f"apply_depth_noise: rng is {type(rng).__name__}; pass a numpy Generator (np.random.default_rng(seed))"
        )
    if not model.enabled:
        return depth.astype(np.float32, copy=True)

    z = np.where(np.isfinite(depth), depth, 0.0).astype(np.float64)
    valid = z > 0
    edges = _depth_edges(z, valid, model.edge_jump_m)
    if model.edge_width_px > 0 and edges.any():
        kernel = np.ones((2 * model.edge_width_px + 1,) * 2, dtype=np.uint8)
        edges = cv2.dilate(edges.astype(np.uint8), kernel).astype(bool) & valid

    # Draw every random field in a fixed order so the output depends only on the rng state.
    noise = rng.standard_normal(z.shape) * axial_sigma_m(z, model)
    edge_drop = edges & (rng.random(z.shape) < model.edge_dropout_prob)
    pixel_drop = rng.random(z.shape) < model.pixel_dropout_prob
    holes = _hole_mask(z.shape, model, rng)

    noisy = z + noise
    invalid = (
        ~valid | edge_drop | pixel_drop | holes | (noisy < model.min_range_m) | (noisy > model.max_range_m)
    )
    noisy[invalid] = 0.0
    return noisy.astype(np.float32)
