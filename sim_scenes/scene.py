"""Table scenes settled by physics, with exact ground truth and occlusion as a control.

``SceneGenerator(library).generate(config) -> Frame``:

1. Pick the objects: the occlusion target (``config.targets[0]``, or a random one from
   ``config.target_split``), further ``targets``, ``distractors`` random objects, and, when a
   visibility band is requested, ``occluders`` objects suited to hiding the target.
2. Physics (an ``MjSpec`` model per scene, collision geometry only): target and distractors
   drop onto the table from just above it in random orientations and settle; occluders settle
   standing on a parking pad off-table (their resting pose is what the search moves around).
   With a band requested, distractors keep out of the corridor between camera and target, so
   clutter does not hide the target by accident; the search still measures with them present.
3. Camera: azimuth, elevation and distance drawn from the config's ranges, looking at the
   target's centre. Intrinsics: ``fy = (H/2)/tan(fovy/2)`` (default fovy 45 deg: fy = 579.4 px
   at 640x480, like a Kinect/PrimeSense), principal point at the image centre.
4. Occlusion search (``sim_scenes.occlusion``) with coarse renders of the target's window;
   the chosen placement is settled by physics and verified by the full-resolution renders.
5. Full-resolution renders: RGB + depth (one pass), segmentation, and each instance's amodal
   mask in a window around it that may extend past the image border (clipped to BOP's 3x
   canvas), so ``px_count_all`` and ``visib_fract`` are exactly BOP's.

Everything random draws from ``np.random.default_rng(config.seed)``: the same config gives
identical arrays and meta. Timings (not deterministic) are in ``generator.last_timings_s``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import mujoco
import numpy as np

from sim_scenes.conventions import MM_PER_M, intrinsics_from_fovy, invert_T, look_at_T_world_cam
from sim_scenes.depth_noise import DepthNoiseModel, apply_depth_noise
from sim_scenes.errors import OcclusionRequestError, SimScenesError
from sim_scenes.objects import ObjectAsset, ObjectLibrary
from sim_scenes.occlusion import OccluderCandidate, SearchOutcome, check_band, in_band, search_occlusion
from sim_scenes.render import TABLE_TEXTURES, Lighting, PixelWindow, SceneRenderer, TableLook
from sim_scenes.types import Frame, InstanceGT

__all__ = [
    "SceneConfig",
    "SceneConfigError",
    "SceneGenerator",
    "PHYSICS_TIMESTEP_S",
    "CONTACT_FRICTION",
    "CONTACT_SOLREF",
    "CONTACT_CONDIM",
    "GEOM_TYPES",
]

log = logging.getLogger(__name__)

_PARK_X_M = 20.0  # the occluders' parking pad, far off the table (physics only, never rendered)
#: Physics of the scenes (public so other simulations of the same scenes rest objects alike).
PHYSICS_TIMESTEP_S = 0.004  # resting contact only (drops of a few mm): larger steps are stable
CONTACT_FRICTION = (0.9, 0.01, 0.001)
CONTACT_SOLREF = (0.01, 1.0)  # time constant >= 2 timesteps (MuJoCo's stability rule)
CONTACT_CONDIM = 4  # torsional friction: cans and bottles stop spinning
#: The MuJoCo geom type of each primitive collision part kind (``CollisionPart.kind``; ``mesh``
#: parts become mesh geoms): the scene generator and the pick scenes (``sim_scenes.pick_scene``).
GEOM_TYPES = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
}
_TIMESTEP_S = PHYSICS_TIMESTEP_S
_FRICTION = CONTACT_FRICTION
_SOLREF = CONTACT_SOLREF
_DEPTH_NOISE_STREAM = 0xD3A7  # spawn key of the depth-noise generator
_MAX_TARGET_DIAMETER_MM = 240.0  # random targets must be small enough for the occluders to hide (not the basket, pan)


class SceneConfigError(SimScenesError, ValueError):
    """A SceneConfig value that is out of range or of the wrong type."""


@dataclass(frozen=True)
class SceneConfig:
    """Everything that defines a scene. Lengths in metres, angles in degrees, sizes in pixels.

    Attributes:
        targets: objects (names or obj_ids) that must appear; the first is the occlusion target.
            Empty: one random target from ``target_split``.
        target_split: "test" | "val" | "train" | "all": where a random target comes from (the
            validation objects are in ``ObjectLibrary.default(validation=True)`` only).
        distractors: number of random clutter objects.
        occluders: objects available to the occlusion search (used only with ``visibility``).
        visibility: requested (lo, hi) visible fraction of the target, or None for no control.
        max_tries: camera/occluder re-draws before a band is declared unreachable.
        table_size_xy_m, table_height_m: the table top; objects stand on it.
        table_texture: one of ``sim_scenes.render.TABLE_TEXTURES`` or "random".
        lighting: "random" (light directions and intensities, shadows on/off, table colour) or "fixed".
        camera_distance_m: (min, max) distance from the target centre.
        camera_elevation_deg: (min, max) elevation above the table plane.
        width, height, fovy_deg: image size and vertical field of view.
        depth_noise: a ``sim_scenes.depth_noise.DepthNoiseModel`` (stored as its dict) or None (off).
            Applied after the masks, with its own generator derived from ``seed``, so switching it
            on changes nothing else in the scene.
        settle_time_s: maximum simulated settling time.
        seed: the only source of randomness.
    """

    targets: tuple[str | int, ...] = ()
    target_split: str = "test"
    distractors: int = 4
    occluders: int = 3
    visibility: tuple[float, float] | None = None
    max_tries: int = 6
    table_size_xy_m: tuple[float, float] = (1.2, 0.9)
    table_height_m: float = 0.75
    table_texture: str = "random"
    lighting: str = "random"
    camera_distance_m: tuple[float, float] = (0.5, 0.85)
    camera_elevation_deg: tuple[float, float] = (15.0, 50.0)
    width: int = 640
    height: int = 480
    fovy_deg: float = 45.0
    depth_noise: dict[str, Any] | None = None
    settle_time_s: float = 1.2
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "targets", tuple(self.targets))
        for name in ("table_size_xy_m", "camera_distance_m", "camera_elevation_deg"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 2:
                raise SceneConfigError(f"SceneConfig.{name}={getattr(self, name)!r}: expected two numbers")
            object.__setattr__(self, name, value)
        if self.visibility is not None:
            object.__setattr__(self, "visibility", check_band(self.visibility))
        if self.target_split not in ("test", "val", "train", "all"):
            raise SceneConfigError(
                f"SceneConfig.target_split={self.target_split!r}: pick 'test', 'val', 'train' or 'all'"
            )
        for name in ("distractors", "occluders", "max_tries", "width", "height", "seed"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
                raise SceneConfigError(f"SceneConfig.{name}={value!r}: expected an integer")
        if self.seed < 0:
            raise SceneConfigError(f"SceneConfig.seed={self.seed}: seeds are non-negative integers")
        if self.distractors < 0 or self.occluders < 0:
            raise SceneConfigError("SceneConfig.distractors and .occluders must be >= 0")
        if self.max_tries < 1:
            raise SceneConfigError(f"SceneConfig.max_tries={self.max_tries}: must be >= 1")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise SceneConfigError(f"image size {self.width}x{self.height}: width and height must lie in 16..4096")
        if not 5.0 <= self.fovy_deg <= 120.0:
            raise SceneConfigError(f"SceneConfig.fovy_deg={self.fovy_deg}: expected degrees in [5, 120]")
        d0, d1 = self.camera_distance_m
        if not 0.15 <= d0 <= d1 <= 5.0:
            raise SceneConfigError(f"camera_distance_m={self.camera_distance_m}: expected 0.15 <= min <= max <= 5 (metres)")
        e0, e1 = self.camera_elevation_deg
        if not 2.0 <= e0 <= e1 <= 85.0:
            raise SceneConfigError(
                f"camera_elevation_deg={self.camera_elevation_deg}: expected 2 <= min <= max <= 85 (degrees above the table)"
            )
        if min(self.table_size_xy_m) < 0.3 or self.table_height_m < 0.0:
            raise SceneConfigError(f"table {self.table_size_xy_m} m: sides must be >= 0.3 m and the height >= 0")
        if self.table_texture != "random" and self.table_texture not in TABLE_TEXTURES:
            raise SceneConfigError(f"table_texture={self.table_texture!r}: pick 'random' or one of {TABLE_TEXTURES}")
        if self.lighting not in ("random", "fixed"):
            raise SceneConfigError(f"lighting={self.lighting!r}: pick 'random' or 'fixed'")
        if not 0.05 <= self.settle_time_s <= 10.0:
            raise SceneConfigError(f"settle_time_s={self.settle_time_s}: expected 0.05..10 seconds")
        if self.depth_noise is not None:
            noise = self.depth_noise
            if isinstance(noise, DepthNoiseModel):
                noise = noise.to_dict()
            if not isinstance(noise, dict):
                raise SceneConfigError(
                    f"depth_noise={noise!r}: pass a DepthNoiseModel, a dict of its fields, or None (off)"
                )
            DepthNoiseModel.from_dict(noise)  # unknown keys or bad values fail here, not mid-dataset
            object.__setattr__(self, "depth_noise", dict(noise))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) OpenCV intrinsics of this config's camera."""
        return intrinsics_from_fovy(self.fovy_deg, self.width, self.height)

    def replace(self, **changes: Any) -> SceneConfig:
        """A copy with some fields changed (validated again)."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(changes)
        return SceneConfig(**values)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (tuples become lists)."""
        out = asdict(self)
        for key, value in out.items():
            if isinstance(value, tuple):
                out[key] = list(value)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SceneConfig:
        """Inverse of ``to_dict``; unknown keys are an error (a typo must not be ignored)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise SceneConfigError(f"SceneConfig: unknown keys {unknown}; known keys are {sorted(known)}")
        kwargs = dict(data)
        for key in ("targets", "table_size_xy_m", "camera_distance_m", "camera_elevation_deg", "visibility"):
            if key in kwargs and kwargs[key] is not None:
                kwargs[key] = tuple(kwargs[key])
        return cls(**kwargs)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> SceneConfig:
        return cls.from_dict(json.loads(text))


# ---------------------------------------------------------------------------------------------
# Physics


@dataclass
class _Physics:
    """One scene's collision model: a table, the occluders' parking pad, free bodies by name."""

    model: mujoco.MjModel
    data: mujoco.MjData
    qpos_adr: dict[str, int]
    body_id: dict[str, int]
    static_bodies: frozenset[int] = field(default_factory=frozenset)

    def pose(self, name: str) -> np.ndarray:
        b = self.body_id[name]
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[b].reshape(3, 3)
        T[:3, 3] = self.data.xpos[b]
        return T

    def set_pose(self, name: str, T: np.ndarray) -> None:
        a = self.qpos_adr[name]
        self.data.qpos[a : a + 3] = T[:3, 3]
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(T[:3, :3]).ravel())
        self.data.qpos[a + 3 : a + 7] = q
        dof = self.model.jnt_dofadr[self.model.body_jntadr[self.body_id[name]]]
        self.data.qvel[dof : dof + 6] = 0.0

    def collides(self, name: str, tolerance_m: float = 0.0005) -> bool:
        """Whether body ``name`` penetrates any other body (the table and pad excepted)."""
        mujoco.mj_fwdPosition(self.model, self.data)
        b = self.body_id[name]
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            b1, b2 = self.model.geom_bodyid[c.geom[0]], self.model.geom_bodyid[c.geom[1]]
            if b not in (b1, b2):
                continue
            other = b2 if b1 == b else b1
            if other not in self.static_bodies and c.dist < -tolerance_m:
                return True
        return False

    def settle(self, max_time_s: float, min_time_s: float = 0.15) -> float:
        """Step until every body rests (|v| < 5 mm/s, |w| < 0.1 rad/s) or ``max_time_s``; returns sim time."""
        steps_per_check = 12
        t = 0.0
        while t < max_time_s:
            mujoco.mj_step(self.model, self.data, nstep=steps_per_check)
            t += steps_per_check * _TIMESTEP_S
            if t >= min_time_s:
                v = self.data.qvel.reshape(-1, 6) if self.model.nv else np.zeros((0, 6))
                if len(v) == 0 or (np.abs(v[:, :3]).max() < 0.005 and np.abs(v[:, 3:]).max() < 0.1):
                    break
        # Come to rest: a can still rolling slowly on the flat table is in neutral equilibrium, and
        # zero velocity keeps it where the renders (and the occlusion search) see it.
        self.data.qvel[:] = 0.0
        mujoco.mj_kinematics(self.model, self.data)
        return t

    def max_penetration_m(self) -> float:
        """Deepest contact penetration (>= 0) in the current state."""
        mujoco.mj_fwdPosition(self.model, self.data)
        if self.data.ncon == 0:
            return 0.0
        return float(max(0.0, -min(self.data.contact[i].dist for i in range(self.data.ncon))))


def _add_collision_geoms(spec: mujoco.MjSpec, body: mujoco.MjsBody, asset: ObjectAsset) -> None:
    parts = asset.collision_parts
    volume = sum(p.volume_m3() for p in parts)
    density = asset.mass_kg / max(volume, 1e-9)
    for k, part in enumerate(parts):
        geom = body.add_geom()
        geom.name = f"{asset.name}_col{k}"
        geom.friction = _FRICTION
        geom.solref = _SOLREF
        geom.condim = CONTACT_CONDIM
        geom.density = density
        if part.kind == "mesh":
            mesh = spec.add_mesh()
            mesh.name = f"{asset.name}_hull{k}"
            mesh.uservert = np.asarray(part.vertices_m, dtype=np.float64).ravel().tolist()
            mesh.maxhullvert = -1  # parts come bounded (objects.MAX_HULL_VERTICES): use them as they are
            geom.type = mujoco.mjtGeom.mjGEOM_MESH
            geom.meshname = mesh.name
        else:
            geom.type = GEOM_TYPES[part.kind]
            geom.size = np.asarray(part.size_m, dtype=np.float64)
            geom.pos = np.asarray(part.pos_m, dtype=np.float64)
            geom.quat = np.asarray(part.quat_wxyz, dtype=np.float64)


def _build_physics(objects: Mapping[str, tuple[ObjectAsset, np.ndarray]], table: TableLook) -> _Physics:
    spec = mujoco.MjSpec()
    spec.modelname = "waldo_scene_physics"
    spec.option.timestep = _TIMESTEP_S
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 5.0
    world = spec.worldbody
    top = table.height_m
    for name, x, (sx, sy) in (("table", 0.0, table.size_xy_m), ("parking", _PARK_X_M, (6.0, 2.0))):
        body = world.add_body()
        body.name = name
        body.pos = [x, 0.0, top - 0.5 * table.thickness_m]
        geom = body.add_geom()
        geom.name = name
        geom.type = mujoco.mjtGeom.mjGEOM_BOX
        geom.size = [0.5 * sx, 0.5 * sy, 0.5 * table.thickness_m]
        geom.friction = _FRICTION
        geom.solref = _SOLREF
        geom.condim = CONTACT_CONDIM
    for name, (asset, T) in objects.items():
        body = world.add_body()
        body.name = name
        body.pos = T[:3, 3]
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(T[:3, :3]).ravel())
        body.quat = q
        body.add_freejoint()
        _add_collision_geoms(spec, body, asset)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    qpos_adr, body_id = {}, {}
    for name in objects:
        b = model.body(name).id
        body_id[name] = b
        qpos_adr[name] = int(model.jnt_qposadr[model.body_jntadr[b]])
    static = frozenset({0, model.body("table").id, model.body("parking").id})
    return _Physics(model, data, qpos_adr, body_id, static)


# ---------------------------------------------------------------------------------------------
# Geometry helpers


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    return R.reshape(3, 3)


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _standing_rotation(asset: ObjectAsset, rng: np.random.Generator) -> np.ndarray:
    """Longest model axis up (flat objects: shortest axis up), random yaw: how an occluder stands."""
    size = asset.size_xyz_mm
    order = np.argsort(size)[::-1]  # longest first
    if size[order[2]] < 0.25 * size[order[0]]:
        order = order[[2, 0, 1]]  # a plate or pan lies flat
    R = np.zeros((3, 3))
    R[2, order[0]] = 1.0  # world z <- the vertical model axis
    R[0, order[1]] = 1.0
    R[1, order[2]] = 1.0
    if np.linalg.det(R) < 0:
        R[1] *= -1.0
    return _rot_z(float(rng.uniform(0, 2 * np.pi))) @ R


def _collision_points(asset: ObjectAsset) -> np.ndarray:
    return asset.collision_points_m


def _drop_pose(points_body: np.ndarray, R: np.ndarray, xy: np.ndarray, table_top_m: float, clearance_m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    low = float((points_body @ R.T)[:, 2].min())
    T[:3, 3] = [xy[0], xy[1], table_top_m - low + clearance_m]
    return T


def _footprint_radius(points_body: np.ndarray, R: np.ndarray) -> float:
    xy = (points_body @ R.T)[:, :2]
    return float(np.linalg.norm(xy - xy.mean(axis=0), axis=1).max())


def _bbox_xywh(mask: np.ndarray, u0: int = 0, v0: int = 0) -> tuple[int, int, int, int]:
    """BOP bbox [x, y, w, h] (w = x_max - x_min, as bop_toolkit's calc_2d_bbox) or -1s when empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows) == 0:
        return (-1, -1, -1, -1)
    cols = np.flatnonzero(mask.any(axis=0))
    x0, x1 = int(cols[0]) + u0, int(cols[-1]) + u0
    y0, y1 = int(rows[0]) + v0, int(rows[-1]) + v0
    return (x0, y0, x1 - x0, y1 - y0)


# ---------------------------------------------------------------------------------------------
# Generator


@dataclass(frozen=True)
class _Choice:
    target: str
    others: tuple[str, ...]  # further targets + distractors
    occluders: tuple[str, ...]


class SceneGenerator:
    """Generates ``Frame``s from ``SceneConfig``s with objects from one ``ObjectLibrary``.

    The renderer (one GL context holding every library object) is built on first use and
    rebuilt only when the library changes; close with ``close()`` or use ``with``.
    """

    def __init__(self, library: ObjectLibrary) -> None:
        self.library = library
        self._renderer: SceneRenderer | None = None
        self._renderer_key: tuple[int, int, int] | None = None
        #: Wall-clock seconds of the last ``generate`` call by stage: physics, search, renders (all full
        #: renders of all tries), final_renders (the last full pass alone), total.
        self.last_timings_s: dict[str, float] = {}

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None

    def __enter__(self) -> SceneGenerator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def renderer(self, width: int = 640, height: int = 480) -> SceneRenderer:
        """The shared scene renderer (built for the current library on first use)."""
        key = (self.library.version, 2 * width, 2 * height)
        if self._renderer is None or self._renderer_key is None or key[0] != self._renderer_key[0] or (
            key[1] > self._renderer_key[1] or key[2] > self._renderer_key[2]
        ):
            self.close()
            self._renderer = SceneRenderer(list(self.library), max_width=key[1], max_height=key[2])
            self._renderer_key = key
        return self._renderer

    # -- public ---------------------------------------------------------------------------------------
    def generate(self, config: SceneConfig) -> Frame:
        """Build, settle, (occlude,) and render one scene. See the module docstring for the steps.

        Raises ``UnknownObjectError`` for unknown targets, ``SceneConfigError`` when the library
        cannot supply the requested objects, and ``OcclusionRequestError`` when the band was
        not reached within ``config.max_tries``.
        """
        t_start = time.perf_counter()
        rng = np.random.default_rng(config.seed)
        renderer = self.renderer(config.width, config.height)
        choice = self._choose_objects(config, rng)
        timings = {"physics": 0.0, "search": 0.0, "renders": 0.0}
        last_render_s = float("nan")

        t0 = time.perf_counter()
        table = self._table_look(config, rng)
        lighting = self._lighting(config, rng)
        azimuth = float(rng.uniform(0.0, 2.0 * np.pi))
        for drop in range(3):  # a target that rolls off the table is dropped again (same stream: deterministic)
            settled = self._settle_scene(config, choice, table, azimuth, rng)
            if settled is not None:
                break
            log.debug("drop %d: the target left the table; dropping again", drop + 1)
        else:
            raise SimScenesError(
                f"target {choice.target!r} rolled off the table in 3 drops; use a larger table_size_xy_m or another seed"
            )
        physics, on_table, parking = settled
        timings["physics"] += time.perf_counter() - t0

        K = config.K
        target = choice.target
        band = config.visibility
        occluders = [n for n in choice.occluders]
        tries = 0
        evaluations = 0
        removed: list[str] = []
        result: tuple[Frame, float] | None = None
        best_v = float("nan")
        used_occluder: list[str] = []
        camera_info: dict[str, float] = {}
        for attempt in range(config.max_tries):
            tries = attempt + 1
            elevation = float(rng.uniform(*config.camera_elevation_deg))
            distance = float(rng.uniform(*config.camera_distance_m))
            T_target = physics.pose(target)
            centre = T_target[:3, 3]
            el, az = math.radians(elevation), azimuth
            eye = centre + distance * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            T_world_cam = look_at_T_world_cam(eye, centre)
            camera_info = {"azimuth_deg": math.degrees(az), "elevation_deg": elevation, "distance_m": distance}
            renderer.set_camera(T_world_cam, K, config.width, config.height)
            poses = {n: physics.pose(n) for n in on_table}
            renderer.set_scene(poses, table, lighting)

            used_occluder = []
            present = list(on_table)
            if band is not None:
                for name in occluders:  # every try starts with the occluders on their pad
                    physics.set_pose(name, parking[name])
                t0 = time.perf_counter()
                order = occluders[attempt % len(occluders) :] + occluders[: attempt % len(occluders)] if occluders else []
                outcome = self._search(renderer, physics, target, on_table, order, parking, eye, band, rng, removed)
                present = list(on_table)
                evaluations += outcome.evaluations
                timings["search"] += time.perf_counter() - t0
                if not outcome.success:
                    log.debug("try %d: %s", tries, outcome.reason)
                    if not math.isnan(outcome.visib_fract) and (
                        math.isnan(best_v) or abs(outcome.visib_fract - sum(band) / 2) < abs(best_v - sum(band) / 2)
                    ):
                        best_v = outcome.visib_fract
                    continue
                t0 = time.perf_counter()
                placed = self._place_occluders(physics, config, target, occluders, parking, outcome, eye, rng)
                physics.settle(0.3, min_time_s=0.05)
                timings["physics"] += time.perf_counter() - t0
                used_occluder = [p.name for p in outcome.placements]
                present += placed
            t0 = time.perf_counter()
            poses = {n: physics.pose(n) for n in present}
            frame = self._render_frame(renderer, config, poses, table, lighting, T_world_cam)
            last_render_s = time.perf_counter() - t0
            timings["renders"] += last_render_s
            frame.meta["max_penetration_mm"] = physics.max_penetration_m() * MM_PER_M
            v = frame.instances[0].visib_fract
            if band is not None:
                log.debug("try %d: search estimate %.3f, rendered %.3f", tries, outcome.visib_fract, v)
            if band is None or in_band(v, band):
                result = (frame, v)
                break
            if math.isnan(best_v) or abs(v - sum(band) / 2) < abs(best_v - sum(band) / 2):
                best_v = v
            # next try: a fresh elevation/distance (same azimuth: the clutter corridor stays clear)
        # "final_renders": the one full-resolution pass a scene cannot avoid (RGB-D, segmentation, amodal masks)
        self.last_timings_s = {**timings, "final_renders": last_render_s, "total": time.perf_counter() - t_start}
        if result is None:  # only with a band: without one the first try always succeeds
            lo, hi = band if band is not None else (0.0, 1.0)
            raise OcclusionRequestError(
                f"visibility ({lo}, {hi}) for target {target!r} was not reached in {tries} tries "
                f"(closest visible fraction {best_v:.3f}, occluders {occluders}); try a smaller target, more "
                "occluders (config.occluders), a lower camera elevation range, more max_tries, or another seed"
            )
        frame, v = result
        meta = {
            "requested_visibility": None if band is None else [band[0], band[1]],
            "achieved_visib_fract": float(v),
            "target": target,
            "tries": tries,
            "search_evaluations": evaluations,
            "occluders_in_front": used_occluder,
            "removed_clutter": removed,
            "camera": camera_info,
            "config": config.to_dict(),
        }
        return Frame(
            rgb=frame.rgb,
            depth_m=frame.depth_m,
            segmentation=frame.segmentation,
            K=frame.K,
            T_world_cam=frame.T_world_cam,
            instances=frame.instances,
            target_index=0,
            meta={**frame.meta, **meta},
        )

    # -- steps ----------------------------------------------------------------------------------------
    def _choose_objects(self, config: SceneConfig, rng: np.random.Generator) -> _Choice:
        lib = self.library
        explicit = [lib.get(t).name for t in config.targets]  # UnknownObjectError with hints
        if len(set(explicit)) != len(explicit):
            raise SceneConfigError(f"targets {list(config.targets)} name an object twice; each object appears once")
        if explicit:
            target = explicit[0]
        else:
            split = None if config.target_split == "all" else config.target_split
            pool = [
                n for n in lib.names(split=split) if lib.get(n).diameter_mm <= _MAX_TARGET_DIAMETER_MM
            ] or lib.names(split=split)
            if not pool:
                where = (
                    "ObjectLibrary.default(validation=True) holds the validation objects"
                    if config.target_split == "val" else "add one"
                )
                raise SceneConfigError(f"the library has no {config.target_split!r} object to use as target; {where}")
            target = str(rng.choice(pool))
        taken = {target, *explicit}
        rest = [n for n in lib.names() if n not in taken]
        n_occ = config.occluders if config.visibility is not None else 0
        need = config.distractors + n_occ
        if len(rest) < need:
            raise SceneConfigError(
                f"the scene needs {need} objects besides the targets (distractors {config.distractors} + "
                f"occluders {n_occ}) but the library has only {len(rest)} more; lower the counts or add meshes"
            )
        occluders: list[str] = []
        if n_occ:
            occluders = self._pick_occluders(target, rest, n_occ, config.visibility, rng)
        rest = [n for n in rest if n not in occluders]
        distractors = [str(n) for n in rng.choice(rest, size=config.distractors, replace=False)] if config.distractors else []
        return _Choice(target, tuple(explicit[1:] + distractors), tuple(occluders))

    def _pick_occluders(
        self, target: str, pool: list[str], count: int, band: tuple[float, float] | None, rng: np.random.Generator
    ) -> list[str]:
        """Occluders big enough to hide the target (heavier bands need taller and wider ones)."""
        t_size = np.sort(self.library.get(target).size_xyz_mm)[::-1]

        def cover(name: str) -> float:
            o = np.sort(self.library.get(name).size_xyz_mm)[::-1]
            # a standing occluder shows its longest side as height and the second as width;
            # flat things (plates, pans) fall over and only show their thickness
            height = o[0] if o[2] >= 0.25 * o[0] else o[2]
            return float(min(height / t_size[0], o[1] / t_size[1]))

        scores = {n: cover(n) for n in pool}
        hi = 1.0 if band is None else band[1]
        threshold = 1.1 if hi <= 0.5 else 0.8 if hi <= 0.8 else 0.5
        eligible = [n for n in pool if scores[n] >= threshold]
        ranked = sorted(pool, key=lambda n: -scores[n])
        if len(eligible) < count:
            eligible = ranked[: max(count, 3)]
        chosen = [str(n) for n in rng.choice(eligible, size=min(count, len(eligible)), replace=False)]
        # try the best cover first: it is the likeliest to reach heavy occlusion
        return sorted(chosen, key=lambda n: -scores[n])

    def _table_look(self, config: SceneConfig, rng: np.random.Generator) -> TableLook:
        texture = config.table_texture
        if texture == "random":
            texture = str(rng.choice(TABLE_TEXTURES))
        if config.lighting == "random":
            rgb = tuple(float(c) for c in rng.uniform(0.35, 0.95, size=3))
            floor = tuple(float(c) for c in np.full(3, rng.uniform(0.3, 0.7)))
        else:
            rgb, floor = (0.75, 0.6, 0.45), (0.5, 0.5, 0.5)
        return TableLook(
            size_xy_m=config.table_size_xy_m,
            height_m=config.table_height_m,
            texture=texture,
            rgb=rgb,  # type: ignore[arg-type]
            floor_rgb=floor,  # type: ignore[arg-type]
        )

    def _lighting(self, config: SceneConfig, rng: np.random.Generator) -> Lighting:
        if config.lighting == "fixed":
            return Lighting()
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(math.radians(35), math.radians(85))
        key = (-math.cos(el) * math.cos(az), -math.cos(el) * math.sin(az), -math.sin(el))
        az2 = az + np.pi + rng.uniform(-0.8, 0.8)
        fill = (-0.6 * math.cos(az2), -0.6 * math.sin(az2), -0.8)
        return Lighting(
            key_dir=key,
            key_diffuse=float(rng.uniform(0.45, 0.85)),
            fill_dir=fill,
            fill_diffuse=float(rng.uniform(0.1, 0.35)),
            ambient=float(rng.uniform(0.15, 0.4)),
            headlight=float(rng.uniform(0.05, 0.25)),
            shadows=bool(rng.random() < 0.5),  # overcast half the time; the shadow pass doubles RGB cost
        )

    def _settle_scene(
        self, config: SceneConfig, choice: _Choice, table: TableLook, azimuth: float, rng: np.random.Generator
    ) -> tuple[_Physics, list[str], dict[str, np.ndarray]] | None:
        """Drop target and clutter on the table and the occluders on their pad; settle all.

        Returns the physics, the objects resting on the table, and each occluder's resting pose on
        the pad; None when the target left the table.
        """
        lib = self.library
        top = config.table_height_m
        u = np.array([math.cos(azimuth), math.sin(azimuth)])  # horizontal direction target -> camera
        w = np.array([-u[1], u[0]])
        objects: dict[str, tuple[ObjectAsset, np.ndarray]] = {}
        placed: list[tuple[np.ndarray, float]] = []  # (xy, footprint radius)
        half = 0.5 * np.array(config.table_size_xy_m)

        target_asset = lib.get(choice.target)
        pts = _collision_points(target_asset)
        R = _random_rotation(rng)
        xy = rng.uniform(-0.05, 0.05, size=2)
        objects[choice.target] = (target_asset, _drop_pose(pts, R, xy, top, 0.003))
        r_target = _footprint_radius(pts, R)
        placed.append((xy, r_target))
        target_xy = xy
        for name in choice.others:
            asset = lib.get(name)
            pts = _collision_points(asset)
            for _ in range(200):
                R = _random_rotation(rng)
                r = _footprint_radius(pts, R)
                radius = rng.uniform(r_target + r + 0.01, r_target + r + 0.25)
                angle = rng.uniform(0, 2 * np.pi)
                xy = target_xy + radius * np.array([math.cos(angle), math.sin(angle)])
                if np.any(np.abs(xy) > half - r - 0.02):
                    continue
                if any(np.linalg.norm(xy - p) < r + q + 0.005 for p, q in placed):
                    continue
                if config.visibility is not None:
                    # keep out of the corridor between target and camera (and a margin on each side)
                    rel = xy - target_xy
                    along, across = float(rel @ u), float(rel @ w)
                    # (wide enough for an occluder beside the target's front too)
                    if along > -(r + 0.5 * r_target) and abs(across) < r_target + r + 0.06:
                        continue
                break
            else:
                log.debug("no free spot for distractor %s; leaving it out", name)
                continue
            objects[name] = (asset, _drop_pose(pts, R, xy, top, 0.003))
            placed.append((xy, r))
        for k, name in enumerate(choice.occluders):
            asset = lib.get(name)
            pts = _collision_points(asset)
            R = _standing_rotation(asset, rng)
            objects[name] = (asset, _drop_pose(pts, R, np.array([_PARK_X_M - 2.5 + 0.5 * k, 0.0]), top, 0.002))
        physics = _build_physics(objects, table)
        physics.settle(config.settle_time_s)
        on_table = []
        for name in [choice.target, *choice.others]:
            if name not in objects:
                continue
            T = physics.pose(name)
            if T[2, 3] < top - 0.005 or np.any(np.abs(T[:2, 3]) > half):
                if name == choice.target:
                    return None
                log.debug("%s fell off the table; leaving it out", name)
                continue
            on_table.append(name)
        parking = {name: physics.pose(name) for name in choice.occluders}
        return physics, on_table, parking

    def _search(
        self,
        renderer: SceneRenderer,
        physics: _Physics,
        target: str,
        on_table: list[str],
        occluders: list[str],
        parking: dict[str, np.ndarray],
        eye: np.ndarray,
        band: tuple[float, float],
        rng: np.random.Generator,
        removed: list[str],
    ) -> SearchOutcome:
        """Run the occlusion search with coarse renders over the target's window.

        Clutter that settled in the corridor in front of the target, or that hides the target
        below the band by itself (a bottle fallen onto it), is taken off the table first (moved
        from ``on_table`` to ``removed``).
        """
        lib = self.library
        T_target = physics.pose(target)
        window = renderer.object_window(target, T_target, pad_px=2)
        if window is None:
            raise SimScenesError(f"target {target!r} is outside the camera view; check the camera ranges")
        # the visible part must be inside the image; the amodal part counts over the 3x canvas
        scale = max(1, min(window.width, window.height) // 48)
        label = renderer.present.index(target)
        amodal = renderer.render_labels(window, scale, only=[target], static=False) == label
        amodal_px = int(amodal.sum())
        image = renderer.image_window
        visible_window = window.clip(image)
        # only objects whose projection overlaps the target's window can hide it
        blockers = [
            n
            for n in on_table
            if n != target and (w := renderer.object_window(n, physics.pose(n))) is not None and w.clip(window)
        ]
        if visible_window is not None:
            # align the visible window to the coarse grid of the amodal window
            du = (visible_window.u0 - window.u0) // scale * scale
            dv = (visible_window.v0 - window.v0) // scale * scale
            vu0, vv0 = window.u0 + du, window.v0 + dv
            vis_win = PixelWindow(vu0, vv0, window.u1 - vu0, window.v1 - vv0)
        else:
            vis_win = None

        def measure(occluder_poses: dict[str, np.ndarray]) -> float:
            if amodal_px == 0 or vis_win is None:
                return 0.0
            names = [target, *blockers]
            for name, T in occluder_poses.items():
                renderer.set_pose(name, T)
                names.append(name)
            mujoco.mj_kinematics(renderer.model, renderer.data)
            labels = renderer.render_labels(vis_win, scale, only=names, static=True)
            # coarse pixels whose centre lies outside the image are not visible
            v_centre = np.arange(labels.shape[0]) * scale + vis_win.v0 + 0.5 * scale
            u_centre = np.arange(labels.shape[1]) * scale + vis_win.u0 + 0.5 * scale
            rows = (v_centre >= image.v0) & (v_centre < image.v1)
            cols = (u_centre >= image.u0) & (u_centre < image.u1)
            visible = int((labels[np.ix_(rows, cols)] == label).sum())
            return visible / amodal_px

        def collides(name: str, T: np.ndarray) -> bool:
            for other in occluders:  # only the occluder under test stands in the scene
                if other != name:
                    physics.set_pose(other, parking[other])
            physics.set_pose(name, T)
            return physics.collides(name)

        candidates = []
        t_pts = _collision_points(lib.get(target)) @ T_target[:3, :3].T
        t_height = float(np.ptp(t_pts[:, 2]))
        t_width = float(np.ptp(t_pts[:, :2], axis=0).max())
        cover = {}
        for name in occluders:
            T = parking[name]
            pts = _collision_points(lib.get(name))
            candidates.append(OccluderCandidate(name, T[:3, :3].copy(), float(T[2, 3]), pts))
            # how well it can hide the target as it actually rests (height and widest side)
            world = pts @ T[:3, :3].T
            cover[name] = min(float(np.ptp(world[:, 2])) / t_height, float(np.ptp(world[:, :2], axis=0).max()) / t_width)
        if band[1] <= 0.5:  # heavy occlusion: the best cover first
            candidates.sort(key=lambda c: -cover[c.name])
        # occluders start outside the scene (present in the renderer, parked below the floor)
        for name in occluders:
            renderer.set_pose(name, _far_away())
        def take_off_table(name: str) -> None:
            if name in blockers:
                blockers.remove(name)
            on_table.remove(name)
            removed.append(name)
            T = physics.pose(name)
            T[:2, 3] = [_PARK_X_M + 0.4 * len(removed), 0.7]
            physics.set_pose(name, T)
            renderer.set_pose(name, _far_away())
            mujoco.mj_kinematics(renderer.model, renderer.data)

        # clutter that rolled or toppled into the corridor in front of the target would block
        # every occluder placement: it leaves the table
        to_cam = eye[:2] - T_target[:2, 3]
        u = to_cam / max(float(np.linalg.norm(to_cam)), 1e-9)
        w_dir = np.array([-u[1], u[0]])
        r_target = _footprint_radius(_collision_points(lib.get(target)), T_target[:3, :3])
        for name in [n for n in on_table if n != target]:
            T = physics.pose(name)
            rel = T[:2, 3] - T_target[:2, 3]
            r = _footprint_radius(_collision_points(lib.get(name)), T[:3, :3])
            if 0.0 < float(rel @ u) < 0.4 and abs(float(rel @ w_dir)) < r_target + r + 0.01:
                take_off_table(name)
        v_free = measure({})
        while v_free < band[0] and blockers and vis_win is not None:
            # clutter fell onto or in front of the target: take the worst offender off the table
            labels = renderer.render_labels(vis_win, scale, only=[target, *blockers], static=True)
            r0, c0 = (vis_win.v0 - window.v0) // scale, (vis_win.u0 - window.u0) // scale
            sub = amodal[r0 : r0 + labels.shape[0], c0 : c0 + labels.shape[1]]
            hidden = labels[: sub.shape[0], : sub.shape[1]][sub]
            take_off_table(max(blockers, key=lambda n: int((hidden == renderer.present.index(n)).sum())))
            v_free = measure({})
        outcome = search_occlusion(
            band, T_target, _collision_points(lib.get(target)), eye, candidates, measure, collides, rng, v_free=v_free
        )
        for name in occluders:
            renderer.set_pose(name, _far_away())
        return outcome

    def _place_occluders(
        self,
        physics: _Physics,
        config: SceneConfig,
        target: str,
        occluders: list[str],
        parking: dict[str, np.ndarray],
        outcome: SearchOutcome,
        eye: np.ndarray,
        rng: np.random.Generator,
    ) -> list[str]:
        """Put the chosen occluder in front of the target and the others aside on the table."""
        placed: list[str] = []
        for name in occluders:
            physics.set_pose(name, parking[name])
        chosen = {p.name for p in outcome.placements} if outcome.success else set()
        for p in outcome.placements if outcome.success else ():
            physics.set_pose(p.name, p.T_world_obj)
            placed.append(p.name)
        T_target = physics.pose(target)
        to_cam = eye[:2] - T_target[:2, 3]
        u = to_cam / max(float(np.linalg.norm(to_cam)), 1e-9)
        w = np.array([-u[1], u[0]])
        half = 0.5 * np.array(config.table_size_xy_m)
        r_target = _footprint_radius(_collision_points(self.library.get(target)), T_target[:3, :3])
        for name in occluders:
            if name in chosen:
                continue
            T_rest = parking[name]
            pts = _collision_points(self.library.get(name))
            r = _footprint_radius(pts, T_rest[:3, :3])
            for _ in range(40):
                angle = rng.uniform(0, 2 * np.pi)
                radius = rng.uniform(r_target + r + 0.02, r_target + r + 0.3)
                xy = T_target[:2, 3] + radius * np.array([math.cos(angle), math.sin(angle)])
                rel = xy - T_target[:2, 3]
                if float(rel @ u) > -(r + 0.5 * r_target) and abs(float(rel @ w)) < r_target + r + 0.03:
                    continue  # never in front of the target: it would change the occlusion
                if np.any(np.abs(xy) > half - r - 0.02):
                    continue
                T = T_rest.copy()
                T[:3, :3] = _rot_z(float(rng.uniform(0, 2 * np.pi))) @ T_rest[:3, :3]
                T[:2, 3] = xy
                physics.set_pose(name, T)
                if not physics.collides(name):
                    placed.append(name)
                    break
            else:
                physics.set_pose(name, T_rest)  # stays parked: not part of this scene
        return placed

    def render_poses(
        self,
        poses_world_obj: Mapping[str | int, np.ndarray],
        T_world_cam_m: np.ndarray,
        config: SceneConfig | None = None,
        table: TableLook | None = None,
        lighting: Lighting | None = None,
    ) -> Frame:
        """Render objects at given poses (no physics, no search) with full ground truth.

        Args:
            poses_world_obj: object name or obj_id -> (4, 4) world pose, translation in metres.
            T_world_cam_m: (4, 4) OpenCV camera pose in the world, translation in metres.
            config: image size, intrinsics and depth noise (default ``SceneConfig()``).
            table, lighting: appearance (defaults: ``TableLook()`` at ``config.table_height_m``, ``Lighting()``).

        ``target_index`` is 0 (the first object); ``meta["objects"]`` lists the names in order.
        """
        config = config or SceneConfig()
        poses = {self.library.get(k).name: np.asarray(T, dtype=np.float64) for k, T in poses_world_obj.items()}
        table = table or TableLook(size_xy_m=config.table_size_xy_m, height_m=config.table_height_m, texture="plain")
        renderer = self.renderer(config.width, config.height)
        renderer.set_camera(T_world_cam_m, config.K, config.width, config.height)
        return self._render_frame(renderer, config, poses, table, lighting or Lighting(), T_world_cam_m)

    def _render_frame(
        self,
        renderer: SceneRenderer,
        config: SceneConfig,
        poses: dict[str, np.ndarray],
        table: TableLook,
        lighting: Lighting,
        T_world_cam: np.ndarray,
    ) -> Frame:
        """The unavoidable full-resolution renders and the BOP ground truth built from them."""
        present = list(poses)
        renderer.set_scene(poses, table, lighting)
        rgb, depth = renderer.render_rgbd()
        labels = renderer.render_labels()
        if config.depth_noise is not None:
            # its own stream: noise on or off never changes the rest of the scene
            noise_rng = np.random.default_rng([config.seed, _DEPTH_NOISE_STREAM])
            depth = apply_depth_noise(depth, DepthNoiseModel.from_dict(config.depth_noise), noise_rng)
        image = renderer.image_window
        T_cam_world = invert_T(T_world_cam)
        instances = []
        for label, name in enumerate(present):
            asset = self.library.get(name)
            T_world_obj = poses[name]
            window = renderer.object_window(name, T_world_obj)
            mask_full = np.zeros((config.height, config.width), dtype=bool)
            px_all = 0
            bbox_obj: tuple[int, int, int, int] = (-1, -1, -1, -1)
            if window is not None:
                amodal = renderer.amodal_mask(name, window)
                px_all = int(amodal.sum())
                bbox_obj = _bbox_xywh(amodal, window.u0, window.v0)
                inside = window.clip(image)
                if inside is not None:
                    mask_full[inside.v0 : inside.v1, inside.u0 : inside.u1] = amodal[
                        inside.v0 - window.v0 : inside.v1 - window.v0, inside.u0 - window.u0 : inside.u1 - window.u0
                    ]
            mask_visib = labels == label
            px_visib = int(mask_visib.sum())
            # The windowed amodal render and the full-image segmentation rasterise the same edges in
            # different frusta; float rounding can flip a boundary pixel. A visible pixel is by
            # definition on the silhouette, so it joins the full mask (and its count).
            stray = mask_visib & ~mask_full
            if stray.any():
                mask_full |= stray
                px_all += int(stray.sum())
                bbox_obj = _bbox_union(bbox_obj, _bbox_xywh(stray))
            T_cam_obj = T_cam_world @ T_world_obj
            instances.append(
                InstanceGT(
                    obj_id=asset.obj_id,
                    R_cam_obj=T_cam_obj[:3, :3].copy(),
                    t_cam_obj_mm=T_cam_obj[:3, 3] * MM_PER_M,
                    mask_full=mask_full,
                    mask_visib=mask_visib,
                    px_count_all=px_all,
                    px_count_valid=int((mask_full & (depth > 0)).sum()),
                    px_count_visib=px_visib,
                    visib_fract=px_visib / px_all if px_all > 0 else 0.0,
                    bbox_obj=bbox_obj,
                    bbox_visib=_bbox_xywh(mask_visib),
                    name=name,
                )
            )
        T_world_cam_mm = T_world_cam.copy()
        T_world_cam_mm[:3, 3] *= MM_PER_M
        return Frame(
            rgb=rgb,
            depth_m=depth.astype(np.float32),
            segmentation=labels.astype(np.int32),
            K=config.K,
            T_world_cam=T_world_cam_mm,
            instances=tuple(instances),
            target_index=0,
            meta={"objects": list(present)},
        )


def _bbox_union(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    """Union of two BOP [x, y, w, h] boxes; (-1, -1, -1, -1) is the empty box."""
    if a[2] < 0:
        return b
    if b[2] < 0:
        return a
    x0, y0 = min(a[0], b[0]), min(a[1], b[1])
    x1, y1 = max(a[0] + a[2], b[0] + b[2]), max(a[1] + a[3], b[1] + b[3])
    return (x0, y0, x1 - x0, y1 - y0)


def _far_away() -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = -50.0
    return T

