"""BOP-format datasets: a crash-safe writer and a validating reader.

Layout written (and read), all lengths in mm, cameras OpenCV (see ``sim_scenes.conventions``)::

    ROOT/
      models/obj_%06d.ply          binary little-endian PLY in mm: x y z nx ny nz (float) and
                                   red green blue (uchar), or texture_u texture_v (float) with
                                   ``comment TextureFile obj_%06d.png``; triangles as
                                   ``list uchar int vertex_indices`` (the types bop_toolkit reads)
      models/models_info.json      diameter, min_x/y/z, size_x/y/z, symmetries_discrete
                                   (flattened 4x4, t in mm), symmetries_continuous ({axis, offset})
      models/models_names.json     (not BOP) obj_id -> object name
      models_eval/                 the same geometry, colours only (bop_toolkit's evaluation reads
                                   models_eval/obj_%06d.ply and models_eval/models_info.json)
      camera.json                  fx, fy, cx, cy, width, height, depth_scale of the first image
      test/000001/rgb/IMID.png     uint8 RGB
      test/000001/depth/IMID.png   uint16; depth PNG x depth_scale = mm (default scale 0.1)
      test/000001/mask/IMID_GTID.png, mask_visib/IMID_GTID.png   uint8 0/255
      test/000001/scene_camera.json    cam_K (9, row-major), depth_scale, cam_R_w2c (9), cam_t_w2c (3, mm)
      test/000001/scene_gt.json        per image [{obj_id, cam_R_m2c, cam_t_m2c}], index = gt_id
      test/000001/scene_gt_info.json   per image [{px_count_all, px_count_valid, px_count_visib,
                                       visib_fract, bbox_obj, bbox_visib}]
      test/000001/scene_occlusion.json (not BOP) per image: occlusion target gt_id / obj_id,
                                       requested visibility band, achieved visib_fract
      test_targets_bop19.json      BOP19 rule: instances with visib_fract >= 0.1
      test_targets_all.json        every instance with at least one visible pixel (keeps the
                                   0-10 % decile, which the paper's UAR needs)
      test_targets_occlusion.json  only each image's occlusion target

Crash safety: every file is written under a temporary name and renamed into place; an image
enters the JSON indexes only after all its PNGs exist; the indexes are rewritten atomically,
``scene_camera.json`` last. The reader lists an image only when ``scene_camera.json`` has it,
so an interrupted run never shows a half-written image.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh

from atomic_files import write_bytes_atomic
from sim_scenes.conventions import invert_T, make_T
from sim_scenes.errors import BopFormatError
from sim_scenes.occlusion import in_band
from sim_scenes.types import Frame, InstanceGT, ModelInfo

__all__ = [
    "BOP19_MIN_VISIB_FRACT",
    "DEFAULT_DEPTH_SCALE_MM",
    "TARGET_PRESETS",
    "Target",
    "ModelEntry",
    "EncodedFrame",
    "BopWriter",
    "encode_frame",
    "BopDataset",
    "write_bop_dataset",
    "write_json_atomic",
]

log = logging.getLogger(__name__)

BOP19_MIN_VISIB_FRACT = 0.1
DEFAULT_DEPTH_SCALE_MM = 0.1
#: preset name -> targets file at the dataset root.
TARGET_PRESETS: dict[str, str] = {
    "bop19": "test_targets_bop19.json",
    "all": "test_targets_all.json",
    "occlusion": "test_targets_occlusion.json",
}
_MODELS_INFO = "models_info.json"
_MODELS_NAMES = "models_names.json"
_OCCLUSION = "scene_occlusion.json"
_UINT16_MAX = 65535


@dataclass(frozen=True)
class Target:
    """One BOP test target: estimate ``inst_count`` instances of ``obj_id`` in an image."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


@dataclass(frozen=True)
class ModelEntry:
    """An object model to export: mesh in the BOP model frame (mm) and its models_info entry."""

    obj_id: int
    mesh_mm: trimesh.Trimesh
    info: ModelInfo
    name: str = ""


# --------------------------------------------------------------------------------------------
# Atomic file helpers


def _write_bytes_atomic(path: Path, data: bytes) -> None:
    # Hidden temporary name of this writer's own in the same directory (so the rename is atomic),
    # never matching a BOP file pattern; stale ones match ``.*.tmp`` (``_remove_stale_tmp``).
    write_bytes_atomic(path, data)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (tuple, set)):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _json_text(content: Any) -> str:
    """BOP-style JSON: one top-level entry per line, integer-like keys in numeric order."""
    if isinstance(content, Mapping):
        items = sorted(content.items(), key=lambda kv: (0, int(kv[0])) if str(kv[0]).isdigit() else (1, str(kv[0])))
        lines = [f'  "{k}": {json.dumps(v, sort_keys=True, default=_json_default)}' for k, v in items]
        return "{\n" + ",\n".join(lines) + "\n}\n"
    if isinstance(content, list):
        lines = [f"  {json.dumps(v, sort_keys=True, default=_json_default)}" for v in content]
        return "[\n" + ",\n".join(lines) + "\n]\n"
    return json.dumps(content, sort_keys=True, default=_json_default) + "\n"


def write_json_atomic(path: str | os.PathLike[str], content: Any) -> None:
    """Write ``content`` as deterministic BOP-style JSON via a temporary file and a rename."""
    _write_bytes_atomic(Path(path), _json_text(content).encode("utf-8"))


def _encode_png(image: np.ndarray, path: Path) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise BopFormatError(f"{path}: OpenCV could not encode a {image.dtype} image of shape {image.shape} as PNG")
    return buf.tobytes()


def _write_png_atomic(path: Path, image: np.ndarray) -> None:
    _write_bytes_atomic(path, _encode_png(image, path))


def _remove_stale_tmp(directory: Path) -> None:
    if directory.is_dir():
        for tmp in directory.glob(".*.tmp"):
            tmp.unlink(missing_ok=True)


# --------------------------------------------------------------------------------------------
# Models


def _texture_image(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """(h, w, 3) uint8 RGB texture of a UV-textured mesh, or None."""
    visual = mesh.visual
    if getattr(visual, "kind", None) != "texture" or getattr(visual, "uv", None) is None:
        return None
    material = visual.material
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    if image is None:
        return None
    return np.asarray(image.convert("RGB"), dtype=np.uint8)


def _ply_bytes(mesh: trimesh.Trimesh, texture_name: str | None) -> bytes:
    """Binary little-endian PLY with normals and colours or per-vertex UVs (bop_toolkit types)."""
    vertices = np.asarray(mesh.vertices, dtype="<f4")
    normals = np.asarray(mesh.vertex_normals, dtype="<f4")
    faces = np.asarray(mesh.faces, dtype="<i4")
    fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if texture_name is None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    else:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    vert = np.empty(len(vertices), dtype=fields)
    vert["x"], vert["y"], vert["z"] = vertices.T
    vert["nx"], vert["ny"], vert["nz"] = normals.T
    if texture_name is None:
        colors = np.asarray(mesh.visual.vertex_colors, dtype=np.uint8)[:, :3]
        vert["red"], vert["green"], vert["blue"] = colors.T
    else:
        uv = np.asarray(mesh.visual.uv, dtype="<f4")
        vert["texture_u"], vert["texture_v"] = uv.T
    face = np.empty(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = faces
    ply_type = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment WALDO-Bench model, units mm"]
    if texture_name is not None:
        header.append(f"comment TextureFile {texture_name}")
    header.append(f"element vertex {len(vertices)}")
    header += [f"property {ply_type[t]} {n}" for n, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()


def _model_info_json(info: ModelInfo) -> dict[str, Any]:
    entry: dict[str, Any] = {"diameter": float(info.diameter_mm)}
    for axis, lo, size in zip("xyz", np.asarray(info.min_xyz_mm, float), np.asarray(info.size_xyz_mm, float), strict=True):
        entry[f"min_{axis}"] = float(lo)
        entry[f"size_{axis}"] = float(size)
    sym_d = np.asarray(info.symmetries_discrete, dtype=np.float64).reshape(-1, 4, 4)
    if len(sym_d):
        entry["symmetries_discrete"] = [T.reshape(16).tolist() for T in sym_d]
    if info.symmetries_continuous:
        entry["symmetries_continuous"] = [
            {"axis": np.asarray(a, float).reshape(3).tolist(), "offset": np.asarray(o, float).reshape(3).tolist()}
            for a, o in info.symmetries_continuous
        ]
    return entry


def _symmetries_sorted(entry: Mapping[str, Any]) -> dict[str, Any]:
    """A models_info entry with its discrete symmetries in a canonical order (a set, for BOP)."""
    out = dict(entry)
    if "symmetries_discrete" in out:
        out["symmetries_discrete"] = sorted(out["symmetries_discrete"], key=lambda T: [round(float(v), 4) for v in T])
    return out


def _same_json_numbers(a: Any, b: Any, atol: float = 1e-6) -> bool:
    """JSON-like values equal up to ``atol`` on every number (a re-derivation's float noise)."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(_same_json_numbers(a[k], b[k], atol) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same_json_numbers(x, y, atol) for x, y in zip(a, b, strict=True))
    if isinstance(a, int | float) and isinstance(b, int | float):
        return abs(float(a) - float(b)) <= atol
    return a == b


def _model_info_from_json(obj_id: int, entry: Any, path: Path, name: str) -> ModelInfo:
    if not isinstance(entry, Mapping):
        raise BopFormatError(f"{path}: entry of obj_id {obj_id} is {type(entry).__name__}; expected an object")
    try:
        diameter = float(entry["diameter"])
        min_xyz = np.array([float(entry[f"min_{a}"]) for a in "xyz"])
        size_xyz = np.array([float(entry[f"size_{a}"]) for a in "xyz"])
    except KeyError as exc:
        raise BopFormatError(f"{path}: obj_id {obj_id} lacks key {exc.args[0]!r} (BOP needs diameter, min_*, size_*)") from None
    except (TypeError, ValueError):
        raise BopFormatError(f"{path}: obj_id {obj_id} has a non-numeric diameter/min/size value") from None
    sym_d_raw = entry.get("symmetries_discrete", [])
    try:
        sym_d = np.array(sym_d_raw, dtype=np.float64).reshape(-1, 4, 4)
    except ValueError:
        raise BopFormatError(f"{path}: obj_id {obj_id} symmetries_discrete must be a list of 16-number lists") from None
    sym_c = []
    for sym in entry.get("symmetries_continuous", []):
        try:
            sym_c.append((np.array(sym["axis"], float).reshape(3), np.array(sym["offset"], float).reshape(3)))
        except (KeyError, TypeError, ValueError):
            raise BopFormatError(
                f"{path}: obj_id {obj_id} symmetries_continuous entries need 'axis' and 'offset' of 3 numbers"
            ) from None
    return ModelInfo(
        obj_id=obj_id,
        diameter_mm=diameter,
        min_xyz_mm=min_xyz,
        size_xyz_mm=size_xyz,
        symmetries_discrete=sym_d,
        symmetries_continuous=tuple(sym_c),
        name=name,
    )


# --------------------------------------------------------------------------------------------
# Frames encoded for writing


@dataclass(frozen=True)
class EncodedFrame:
    """One image ready to be written: its PNG files and BOP index entries, no I/O done.

    Made by ``encode_frame`` wherever the frame was rendered (a worker process or actor), so
    the PNG encoding runs there and only bytes reach the single writer (``BopWriter.write_encoded``).
    """

    scene_id: int
    im_id: int
    depth_scale_mm: float
    rgb_png: bytes
    depth_png: bytes
    mask_pngs: tuple[tuple[bytes, bytes], ...]  # per gt_id: (mask, mask_visib)
    camera: dict[str, Any]  # scene_camera.json entry
    gt: list[dict[str, Any]]  # scene_gt.json entry
    gt_info: list[dict[str, Any]]  # scene_gt_info.json entry
    occlusion: dict[str, Any]  # scene_occlusion.json entry
    sensor: dict[str, Any]  # camera.json, written with the dataset's first image

    @property
    def obj_ids(self) -> tuple[int, ...]:
        return tuple(int(g["obj_id"]) for g in self.gt)


def encode_frame(
    scene_id: int,
    im_id: int,
    frame: Frame,
    depth_scale_mm: float = DEFAULT_DEPTH_SCALE_MM,
    requested_visibility: tuple[float, float] | None = None,
    extra_meta: Mapping[str, Any] | None = None,
) -> EncodedFrame:
    """Check a frame and encode everything ``BopWriter`` writes for it (PNG bytes, index entries).

    ``requested_visibility`` is the occlusion band asked of the generator; ``extra_meta``
    (JSON-able, deterministic) is stored with the image's occlusion record.
    """
    if scene_id <= 0 or im_id < 0:
        raise BopFormatError(f"scene_id={scene_id}, im_id={im_id}: expected scene_id >= 1 and im_id >= 0")
    if not (math.isfinite(depth_scale_mm) and depth_scale_mm > 0):
        raise BopFormatError(f"depth_scale_mm={depth_scale_mm}: expected a positive number (e.g. 0.1)")
    depth_scale_mm = float(depth_scale_mm)
    _check_frame(frame, scene_id, im_id)
    sdir = Path("test") / _scene_dir_name(scene_id)  # only for error messages
    name = f"{im_id:06d}"
    rgb_png = _encode_png(cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), sdir / "rgb" / f"{name}.png")
    depth_png = _encode_png(_depth_png(frame.depth_m, depth_scale_mm, scene_id, im_id), sdir / "depth" / f"{name}.png")
    masks = []
    for gt_id, inst in enumerate(frame.instances):
        mask_name = f"{name}_{gt_id:06d}.png"
        masks.append(
            (
                _encode_png(inst.mask_full.astype(np.uint8) * 255, sdir / "mask" / mask_name),
                _encode_png(inst.mask_visib.astype(np.uint8) * 255, sdir / "mask_visib" / mask_name),
            )
        )
    T_cam_world = invert_T(np.asarray(frame.T_world_cam, dtype=np.float64))
    K = np.asarray(frame.K, dtype=np.float64)
    camera = {
        "cam_K": K.reshape(9).tolist(),
        "depth_scale": depth_scale_mm,
        "cam_R_w2c": T_cam_world[:3, :3].reshape(9).tolist(),
        "cam_t_w2c": T_cam_world[:3, 3].tolist(),
    }
    gt = [
        {
            "obj_id": int(inst.obj_id),
            "cam_R_m2c": np.asarray(inst.R_cam_obj, dtype=np.float64).reshape(9).tolist(),
            "cam_t_m2c": np.asarray(inst.t_cam_obj_mm, dtype=np.float64).reshape(3).tolist(),
        }
        for inst in frame.instances
    ]
    gt_info = [
        {
            "bbox_obj": _bbox_list(inst.bbox_obj),
            "bbox_visib": _bbox_list(inst.bbox_visib),
            "px_count_all": int(inst.px_count_all),
            "px_count_valid": int(inst.px_count_valid),
            "px_count_visib": int(inst.px_count_visib),
            "visib_fract": float(inst.visib_fract),
        }
        for inst in frame.instances
    ]
    target = frame.target
    record: dict[str, Any] = {
        "target_gt_id": frame.target_index,
        "target_obj_id": None if target is None else int(target.obj_id),
        "requested_visibility": None if requested_visibility is None else [float(v) for v in requested_visibility],
        "achieved_visib_fract": None if target is None else float(target.visib_fract),
    }
    if requested_visibility is not None and target is not None:
        record["in_band"] = in_band(float(target.visib_fract), requested_visibility)
    if extra_meta:
        record["meta"] = json.loads(json.dumps(dict(extra_meta), sort_keys=True, default=_json_default))
    sensor = {
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "depth_scale": depth_scale_mm,
        "fx": float(K[0, 0]),
        "fy": float(K[1, 1]),
        "height": frame.height,
        "width": frame.width,
    }
    return EncodedFrame(
        scene_id=int(scene_id),
        im_id=int(im_id),
        depth_scale_mm=depth_scale_mm,
        rgb_png=rgb_png,
        depth_png=depth_png,
        mask_pngs=tuple(masks),
        camera=camera,
        gt=gt,
        gt_info=gt_info,
        occlusion=record,
        sensor=sensor,
    )


def _check_frame(frame: Frame, scene_id: int, im_id: int) -> None:
    where = f"scene {scene_id} image {im_id}"
    rgb = np.asarray(frame.rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise BopFormatError(f"{where}: rgb has shape {rgb.shape} {rgb.dtype}; expected (H, W, 3) uint8")
    shape = rgb.shape[:2]
    if np.asarray(frame.depth_m).shape != shape:
        raise BopFormatError(f"{where}: depth_m has shape {np.asarray(frame.depth_m).shape}; expected {shape}")
    for gt_id, inst in enumerate(frame.instances):
        for attr in ("mask_full", "mask_visib"):
            mask = np.asarray(getattr(inst, attr))
            if mask.shape != shape or mask.dtype != bool:
                raise BopFormatError(
                    f"{where} instance {gt_id}: {attr} is {mask.shape} {mask.dtype}; expected {shape} bool"
                )
        if (inst.mask_visib & ~inst.mask_full).any():
            raise BopFormatError(f"{where} instance {gt_id}: mask_visib has pixels outside mask_full")
        if int(inst.mask_visib.sum()) != int(inst.px_count_visib):
            raise BopFormatError(
                f"{where} instance {gt_id}: px_count_visib={inst.px_count_visib} but mask_visib has "
                f"{int(inst.mask_visib.sum())} pixels"
            )
        if int(inst.px_count_all) < int(inst.mask_full.sum()):
            raise BopFormatError(
                f"{where} instance {gt_id}: px_count_all={inst.px_count_all} is below the "
                f"{int(inst.mask_full.sum())} pixels of mask_full"
            )


def _depth_png(depth_m: np.ndarray, depth_scale_mm: float, scene_id: int, im_id: int) -> np.ndarray:
    ticks = np.rint(np.asarray(depth_m, dtype=np.float64) * (1000.0 / depth_scale_mm))
    # NaN/inf/negative read invalid (0); past the PNG range too, like a sensor past its range,
    # rather than a wrapped value.
    with np.errstate(invalid="ignore"):
        bad = ~(ticks >= 0) | (ticks > _UINT16_MAX)
    if bad.any():
        log.debug("scene %d image %d: %d invalid or out-of-range depth pixels set to 0", scene_id, im_id, bad.sum())
        ticks[bad] = 0
    return ticks.astype(np.uint16)


# --------------------------------------------------------------------------------------------
# Writer


def _scene_dir_name(scene_id: int) -> str:
    return f"{scene_id:06d}"


def _bbox_list(bbox: Iterable[int]) -> list[int]:
    out = [int(v) for v in bbox]
    if len(out) != 4:
        raise BopFormatError(f"a bbox must be [x, y, w, h], got {out}")
    return out




class _SceneIndex:
    """In-memory copy of one scene's JSON indexes (entries of committed images only)."""

    def __init__(self) -> None:
        self.camera: dict[int, dict[str, Any]] = {}
        self.gt: dict[int, list[dict[str, Any]]] = {}
        self.gt_info: dict[int, list[dict[str, Any]]] = {}
        self.occlusion: dict[int, dict[str, Any]] = {}


class BopWriter:
    """Writes frames and models into a BOP dataset; resumes a partly written one.

    Args:
        root: dataset root (created if missing).
        split: image split folder, ``"test"`` by default.
        depth_scale_mm: depth PNG x depth_scale = mm; 0.1 covers 0-6.5535 m at 0.1 mm.
        flush_interval_s: the JSON indexes are rewritten at most this often while writing
            (always on ``flush()``/``close()``); a crash loses at most this much indexed work,
            never consistency.

    Use as a context manager (``close`` flushes). ``completed_image_ids`` lists images already
    committed, so a generator can skip them on a rerun.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "test",
        depth_scale_mm: float = DEFAULT_DEPTH_SCALE_MM,
        flush_interval_s: float = 2.0,
    ) -> None:
        if not (math.isfinite(depth_scale_mm) and depth_scale_mm > 0):
            raise BopFormatError(f"depth_scale_mm={depth_scale_mm}: expected a positive number (e.g. 0.1)")
        self.root = Path(root)
        self.split = split
        self.depth_scale_mm = float(depth_scale_mm)
        self.flush_interval_s = float(flush_interval_s)
        self._scenes: dict[int, _SceneIndex] = {}
        self._dirty: set[int] = set()
        self._last_flush = time.monotonic()
        self._flush_cost_s = 0.0
        for folder in (self.models_dir, self.models_eval_dir):
            folder.mkdir(parents=True, exist_ok=True)
            _remove_stale_tmp(folder)
        _remove_stale_tmp(self.root)
        self._models_info: dict[int, dict[str, Any]] = {}
        self._model_names: dict[int, str] = {}
        if (self.models_dir / _MODELS_INFO).exists():
            reader = BopDataset(self.root, split=split, require_split=False)
            self._models_info = {k: _model_info_json(v) for k, v in reader.models_info.items()}
            self._model_names = {k: v.name for k, v in reader.models_info.items()}
        split_dir = self.root / split
        if split_dir.is_dir():
            # Leftovers of an interrupted write, also in scenes that never got an index.
            for sdir in split_dir.iterdir():
                if sdir.is_dir() and sdir.name.isdigit():
                    for sub in ("", "rgb", "depth", "mask", "mask_visib"):
                        _remove_stale_tmp(sdir / sub)
            reader = BopDataset(self.root, split=split)
            for scene_id in reader.scene_ids():
                self._scenes[scene_id] = self._load_scene(reader, scene_id)

    # -- paths
    @property
    def models_dir(self) -> Path:
        return self.root / "models"

    @property
    def models_eval_dir(self) -> Path:
        return self.root / "models_eval"

    def scene_dir(self, scene_id: int) -> Path:
        return self.root / self.split / _scene_dir_name(scene_id)

    # -- resume
    @staticmethod
    def _load_scene(reader: BopDataset, scene_id: int) -> _SceneIndex:
        index = _SceneIndex()
        raw = reader._raw_scene(scene_id)
        for im_id in reader.image_ids(scene_id):
            index.camera[im_id] = raw.camera[im_id]
            index.gt[im_id] = raw.gt[im_id]
            index.gt_info[im_id] = raw.gt_info[im_id]
            if im_id in raw.occlusion:
                index.occlusion[im_id] = raw.occlusion[im_id]
        return index

    def completed_image_ids(self, scene_id: int) -> set[int]:
        """Image ids whose files and index entries are all written (and will stay listed)."""
        index = self._scenes.get(scene_id)
        return set(index.camera) if index else set()

    def has_model(self, obj_id: int) -> bool:
        return obj_id in self._models_info

    def model_ids(self) -> list[int]:
        """The obj_ids whose models the dataset holds."""
        return sorted(self._models_info)

    def refresh_model_info(self, info: ModelInfo) -> bool:
        """Rewrite the ``models_info`` entry of a model already written when ``info`` differs from it
        (derived data such as the symmetries, re-derived by a newer version; the images and their
        ground truth do not depend on it). Returns whether the entry changed."""
        obj_id = int(info.obj_id)
        if obj_id not in self._models_info:
            raise BopFormatError(f"obj_id {obj_id} has no model in {self.models_dir}; write_model it first")
        entry = _model_info_json(info)
        if _same_json_numbers(_symmetries_sorted(entry), _symmetries_sorted(self._models_info[obj_id])):
            return False  # the same symmetries, perhaps listed in another order
        self._models_info[obj_id] = entry
        info_json = {str(k): v for k, v in self._models_info.items()}
        write_json_atomic(self.models_eval_dir / _MODELS_INFO, info_json)
        write_json_atomic(self.models_dir / _MODELS_INFO, info_json)
        return True

    # -- models
    def write_model(self, model: ModelEntry) -> None:
        """Write ``models/obj_%06d.ply`` (+ texture PNG) and add the models_info entry."""
        obj_id = int(model.obj_id)
        if obj_id <= 0:
            raise BopFormatError(f"obj_id={obj_id}: BOP object ids are positive integers")
        mesh = model.mesh_mm
        if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
            raise BopFormatError(f"model obj_id {obj_id} ({model.name!r}) has an empty mesh; nothing to export")
        stem = f"obj_{obj_id:06d}"
        texture = _texture_image(mesh)
        texture_name = None
        if texture is not None:
            texture_name = f"{stem}.png"
            _write_png_atomic(self.models_dir / texture_name, cv2.cvtColor(texture, cv2.COLOR_RGB2BGR))
        _write_bytes_atomic(self.models_dir / f"{stem}.ply", _ply_bytes(mesh, texture_name))
        # The toolkit's error functions read models_eval/: same geometry, texture baked to colours.
        eval_mesh = mesh
        if texture_name is not None:
            eval_mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, visual=mesh.visual.to_color(), process=False)
        _write_bytes_atomic(self.models_eval_dir / f"{stem}.ply", _ply_bytes(eval_mesh, None))
        self._models_info[obj_id] = _model_info_json(model.info)
        self._model_names[obj_id] = model.name or model.info.name
        info_json = {str(k): v for k, v in self._models_info.items()}
        write_json_atomic(self.models_eval_dir / _MODELS_INFO, info_json)
        write_json_atomic(self.models_dir / _MODELS_NAMES, {str(k): v for k, v in self._model_names.items()})
        write_json_atomic(self.models_dir / _MODELS_INFO, info_json)

    # -- frames
    def write_frame(
        self,
        scene_id: int,
        im_id: int,
        frame: Frame,
        requested_visibility: tuple[float, float] | None = None,
        extra_meta: Mapping[str, Any] | None = None,
    ) -> None:
        """Write one image's PNGs, then stage its index entries (committed on the next flush).

        ``requested_visibility`` is the occlusion band asked of the generator; ``extra_meta``
        (JSON-able, deterministic) is stored with the image's occlusion record.
        """
        self.write_encoded(encode_frame(scene_id, im_id, frame, self.depth_scale_mm, requested_visibility, extra_meta))

    def write_encoded(self, image: EncodedFrame) -> None:
        """Write an image made by ``encode_frame`` (perhaps in another process): its PNGs, then
        its index entries (committed on the next flush). The files equal ``write_frame``'s."""
        if image.depth_scale_mm != self.depth_scale_mm:
            raise BopFormatError(
                f"image {image.im_id} was encoded with depth_scale {image.depth_scale_mm}; this dataset uses {self.depth_scale_mm}"
            )
        scene_id, im_id = image.scene_id, image.im_id
        sdir = self.scene_dir(scene_id)
        for sub in ("rgb", "depth", "mask", "mask_visib"):
            (sdir / sub).mkdir(parents=True, exist_ok=True)
        name = f"{im_id:06d}"
        _write_bytes_atomic(sdir / "rgb" / f"{name}.png", image.rgb_png)
        _write_bytes_atomic(sdir / "depth" / f"{name}.png", image.depth_png)
        for gt_id, (mask_png, visib_png) in enumerate(image.mask_pngs):
            mask_name = f"{name}_{gt_id:06d}.png"
            _write_bytes_atomic(sdir / "mask" / mask_name, mask_png)
            _write_bytes_atomic(sdir / "mask_visib" / mask_name, visib_png)
        if not (self.root / "camera.json").is_file():
            # BOP's dataset-level sensor description (the toolkit reads it for image size and K).
            write_json_atomic(self.root / "camera.json", image.sensor)
        # Every file of the image exists: now its index entries may be staged.
        index = self._scenes.setdefault(scene_id, _SceneIndex())
        index.camera[im_id] = image.camera
        index.gt[im_id] = image.gt
        index.gt_info[im_id] = image.gt_info
        index.occlusion[im_id] = image.occlusion
        self._dirty.add(scene_id)
        # Rewriting the indexes costs O(images); spacing flushes by 20x their cost keeps that
        # overhead near 5 % however large the dataset grows.
        if time.monotonic() - self._last_flush >= max(self.flush_interval_s, 20.0 * self._flush_cost_s):
            self.flush()

    # -- indexes
    def flush(self) -> None:
        """Rewrite the JSON indexes of every changed scene and the targets files, atomically."""
        if not self._dirty:
            self._last_flush = time.monotonic()
            return
        started = time.monotonic()
        for scene_id in sorted(self._dirty):
            index, sdir = self._scenes[scene_id], self.scene_dir(scene_id)
            write_json_atomic(sdir / _OCCLUSION, {str(k): v for k, v in index.occlusion.items()})
            write_json_atomic(sdir / "scene_gt_info.json", {str(k): v for k, v in index.gt_info.items()})
            write_json_atomic(sdir / "scene_gt.json", {str(k): v for k, v in index.gt.items()})
        self._write_targets()
        # scene_camera.json last: it is the list of committed images the reader trusts.
        for scene_id in sorted(self._dirty):
            index = self._scenes[scene_id]
            write_json_atomic(self.scene_dir(scene_id) / "scene_camera.json", {str(k): v for k, v in index.camera.items()})
        self._dirty.clear()
        self._last_flush = time.monotonic()
        self._flush_cost_s = self._last_flush - started

    def _write_targets(self) -> None:
        presets: dict[str, list[dict[str, int]]] = {name: [] for name in TARGET_PRESETS}
        for scene_id in sorted(self._scenes):
            index = self._scenes[scene_id]
            for im_id in sorted(index.gt):
                target_gt_id = index.occlusion.get(im_id, {}).get("target_gt_id")
                counts: dict[str, dict[int, int]] = {name: {} for name in TARGET_PRESETS}
                for gt_id, (gt, info) in enumerate(zip(index.gt[im_id], index.gt_info[im_id], strict=True)):
                    keep = {
                        "bop19": info["visib_fract"] >= BOP19_MIN_VISIB_FRACT,
                        "all": info["px_count_visib"] > 0,
                        "occlusion": gt_id == target_gt_id,
                    }
                    for preset, kept in keep.items():
                        if kept:
                            counts[preset][gt["obj_id"]] = counts[preset].get(gt["obj_id"], 0) + 1
                for preset, per_obj in counts.items():
                    presets[preset] += [
                        {"im_id": im_id, "inst_count": n, "obj_id": obj_id, "scene_id": scene_id}
                        for obj_id, n in sorted(per_obj.items())
                    ]
        for preset, filename in TARGET_PRESETS.items():
            write_json_atomic(self.root / filename, presets[preset])

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> BopWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        # Flush even on an exception: everything staged is complete, so keep it.
        self.close()


def write_bop_dataset(
    root: str | os.PathLike[str],
    frames: Iterable[Frame],
    models: Iterable[ModelEntry],
    scene_id: int = 1,
    split: str = "test",
    depth_scale_mm: float = DEFAULT_DEPTH_SCALE_MM,
    requested_visibility: Sequence[tuple[float, float] | None] | None = None,
) -> int:
    """Write ``frames`` as images 0, 1, ... of one scene plus ``models``; returns the image count.

    ``requested_visibility[i]`` (optional) is the occlusion band frame ``i`` was generated for.
    """
    with BopWriter(root, split=split, depth_scale_mm=depth_scale_mm) as writer:
        for model in models:
            writer.write_model(model)
        count = 0
        for im_id, frame in enumerate(frames):
            band = None if requested_visibility is None else requested_visibility[im_id]
            writer.write_frame(scene_id, im_id, frame, requested_visibility=band)
            count += 1
    return count


# --------------------------------------------------------------------------------------------
# Reader


@dataclass(frozen=True)
class _RawScene:
    camera: dict[int, dict[str, Any]]
    gt: dict[int, list[dict[str, Any]]]
    gt_info: dict[int, list[dict[str, Any]]]
    occlusion: dict[int, dict[str, Any]]


def _load_json(path: Path) -> Any:
    if not path.is_file():
        raise BopFormatError(f"{path}: file is missing; is this a BOP dataset root (with models/ and test/)?")
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except json.JSONDecodeError as exc:
        raise BopFormatError(f"{path}: not valid JSON ({exc}); regenerate or repair the file") from None


def _int_keyed(content: Any, path: Path) -> dict[int, Any]:
    if not isinstance(content, Mapping):
        raise BopFormatError(f"{path}: top level is {type(content).__name__}; expected an object keyed by id")
    out = {}
    for key, value in content.items():
        try:
            out[int(key)] = value
        except ValueError:
            raise BopFormatError(f"{path}: key {key!r} is not an integer id") from None
    return out


def _matrix(values: Any, shape: tuple[int, ...], path: Path, what: str) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise BopFormatError(f"{path}: {what} is not a list of numbers") from None
    if arr.size != int(np.prod(shape)):
        raise BopFormatError(f"{path}: {what} has {arr.size} numbers; expected {int(np.prod(shape))} (row-major)")
    if not np.isfinite(arr).all():
        raise BopFormatError(f"{path}: {what} contains NaN or infinity")
    return arr.reshape(shape)


class BopDataset:
    """Read a BOP dataset (this project's or an official one) with format checks.

    Args:
        root: dataset root holding ``models/`` and the split folder.
        split: ``"test"`` (default), ``"val"``, ``"train_pbr"``...

    Malformed or missing files raise ``BopFormatError`` naming the file and the problem.
    """

    def __init__(self, root: str | os.PathLike[str], split: str = "test", *, require_split: bool = True) -> None:
        self.root = Path(root)
        self.split = split
        if not self.root.is_dir():
            raise BopFormatError(f"{self.root}: dataset root does not exist; generate one with `waldo-bench scenes --out DIR`")
        if require_split and not (self.root / split).is_dir():
            raise BopFormatError(f"{self.root / split}: split folder is missing; expected {split!r} under the dataset root")
        self._raw: dict[int, _RawScene] = {}

    # -- models
    @cached_property
    def models_info(self) -> dict[int, ModelInfo]:
        """obj_id -> ModelInfo from ``models/models_info.json`` (names from models_names.json if present)."""
        path = self.root / "models" / _MODELS_INFO
        raw = _int_keyed(_load_json(path), path)
        names_path = self.root / "models" / _MODELS_NAMES
        names = _int_keyed(_load_json(names_path), names_path) if names_path.is_file() else {}
        return {obj_id: _model_info_from_json(obj_id, raw[obj_id], path, str(names.get(obj_id, ""))) for obj_id in sorted(raw)}

    def model_mesh(self, obj_id: int) -> trimesh.Trimesh:
        """The object's mesh in its BOP model frame (mm), with texture or vertex colours."""
        path = self.root / "models" / f"obj_{int(obj_id):06d}.ply"
        if not path.is_file():
            known = sorted(self.models_info)
            raise BopFormatError(f"{path}: model file is missing (models_info lists obj_ids {known})")
        try:
            mesh = trimesh.load(path, force="mesh", process=False)
        except Exception as exc:  # trimesh raises many types for a corrupt file
            raise BopFormatError(f"{path}: cannot be read as a PLY mesh ({exc})") from None
        if len(mesh.faces) == 0:
            raise BopFormatError(f"{path}: the mesh has no triangles")
        return mesh

    def check_models_info(self) -> None:
        """Raise ``BopFormatError`` naming ``models_info.json`` and the obj_id when an object of the
        ground truth (``scene_gt.json``) has no entry there: its diameter and symmetries are unknown."""
        known = self.models_info
        for scene_id in self.scene_ids():
            for im_id, instances in self._raw_scene(scene_id).gt.items():
                for gt in instances:
                    obj_id = gt.get("obj_id") if isinstance(gt, Mapping) else None
                    if isinstance(obj_id, int) and obj_id not in known:
                        raise BopFormatError(
                            f"{self.root / 'models' / _MODELS_INFO}: obj_id {obj_id} has no entry, but "
                            f"{self.scene_dir(scene_id) / 'scene_gt.json'} (image {im_id}) holds it (entries: "
                            f"{sorted(known)}); restore its entry or regenerate the dataset with `waldo-bench scenes`"
                        )

    # -- scenes and images
    def scene_dir(self, scene_id: int) -> Path:
        return self.root / self.split / _scene_dir_name(scene_id)

    def scene_ids(self) -> list[int]:
        """Scene ids (6-digit folders holding a scene_camera.json), ascending."""
        split_dir = self.root / self.split
        if not split_dir.is_dir():
            return []
        return sorted(
            int(p.name) for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit() and (p / "scene_camera.json").is_file()
        )

    def _raw_scene(self, scene_id: int) -> _RawScene:
        if scene_id in self._raw:
            return self._raw[scene_id]
        sdir = self.scene_dir(scene_id)
        if not (sdir / "scene_camera.json").is_file():
            raise BopFormatError(f"{sdir}: no such scene (scenes present: {self.scene_ids()})")
        paths = {name: sdir / f"{name}.json" for name in ("scene_camera", "scene_gt", "scene_gt_info")}
        camera = _int_keyed(_load_json(paths["scene_camera"]), paths["scene_camera"])
        gt = _int_keyed(_load_json(paths["scene_gt"]), paths["scene_gt"])
        gt_info = _int_keyed(_load_json(paths["scene_gt_info"]), paths["scene_gt_info"])
        occ_path = sdir / _OCCLUSION
        occlusion = _int_keyed(_load_json(occ_path), occ_path) if occ_path.is_file() else {}
        for im_id in camera:
            for name, table in (("scene_gt", gt), ("scene_gt_info", gt_info)):
                if im_id not in table:
                    raise BopFormatError(f"{paths[name]}: image {im_id} is in scene_camera.json but missing here")
            if not isinstance(gt[im_id], list) or not isinstance(gt_info[im_id], list):
                raise BopFormatError(f"{paths['scene_gt']}: image {im_id} entries must be lists (one item per gt_id)")
            if len(gt[im_id]) != len(gt_info[im_id]):
                raise BopFormatError(
                    f"{paths['scene_gt_info']}: image {im_id} has {len(gt_info[im_id])} entries but scene_gt.json "
                    f"has {len(gt[im_id])}"
                )
        raw = _RawScene(camera=camera, gt=gt, gt_info=gt_info, occlusion=occlusion)
        self._raw[scene_id] = raw
        return raw

    def image_ids(self, scene_id: int) -> list[int]:
        """Committed image ids of a scene, ascending."""
        return sorted(self._raw_scene(scene_id).camera)

    def unwritten_images(self) -> tuple[int, int] | None:
        """(missing, planned) when ``waldo-bench scenes`` planned more images (its
        ``generation_config.json``) than the split holds, i.e. an interrupted run; else None."""
        from sim_scenes.dataset import CONFIG_FILE  # late: sim_scenes.dataset imports this module

        path = self.root / CONFIG_FILE
        if self.split != "test" or not path.is_file():  # `scenes` writes the test split only
            return None
        try:
            planned = int(json.loads(path.read_text(encoding="utf-8"))["image_count"])
        except (OSError, ValueError, KeyError, TypeError):
            return None  # not this tool's config: nothing to compare with
        written = sum(len(self.image_ids(s)) for s in self.scene_ids())
        return (planned - written, planned) if written < planned else None

    def _check_image(self, scene_id: int, im_id: int) -> _RawScene:
        raw = self._raw_scene(scene_id)
        if im_id not in raw.camera:
            raise BopFormatError(
                f"{self.scene_dir(scene_id) / 'scene_camera.json'}: no image {im_id} "
                f"({len(raw.camera)} images listed)"
            )
        return raw

    def camera(self, scene_id: int, im_id: int) -> tuple[np.ndarray, float]:
        """(3, 3) intrinsics K and depth_scale (depth PNG x depth_scale = mm)."""
        entry = self._check_image(scene_id, im_id).camera[im_id]
        path = self.scene_dir(scene_id) / "scene_camera.json"
        if "cam_K" not in entry:
            raise BopFormatError(f"{path}: image {im_id} lacks cam_K")
        K = _matrix(entry["cam_K"], (3, 3), path, f"image {im_id} cam_K")
        # zero focal lengths would turn every instance into a "0 observation points" miss downstream
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], (0.0, 0.0, 1.0))):
            raise BopFormatError(
                f"{path}: image {im_id} cam_K is {K.reshape(9).tolist()}; expected [fx, 0, cx, 0, fy, cy, 0, 0, 1] "
                "(row-major, pixels) with fx, fy > 0: repair scene_camera.json or regenerate the dataset"
            )
        raw_scale = entry.get("depth_scale", 1.0)
        try:
            depth_scale = float(raw_scale)
        except (TypeError, ValueError):
            depth_scale = math.nan
        # a zero or negative scale would zero or negate every depth (VSD then scores 0 in silence)
        if not (math.isfinite(depth_scale) and depth_scale > 0):
            raise BopFormatError(
                f"{path}: image {im_id} depth_scale is {raw_scale!r}; expected a positive number "
                "(depth PNG x depth_scale = mm, e.g. 0.1): repair scene_camera.json or regenerate the dataset"
            )
        return K, depth_scale

    def T_world_cam(self, scene_id: int, im_id: int) -> np.ndarray:
        """(4, 4) OpenCV camera pose in the world (mm); identity when the file gives no cam_R_w2c."""
        entry = self._check_image(scene_id, im_id).camera[im_id]
        if "cam_R_w2c" not in entry or "cam_t_w2c" not in entry:
            return np.eye(4)
        path = self.scene_dir(scene_id) / "scene_camera.json"
        R = _matrix(entry["cam_R_w2c"], (3, 3), path, f"image {im_id} cam_R_w2c")
        t = _matrix(entry["cam_t_w2c"], (3,), path, f"image {im_id} cam_t_w2c")
        return invert_T(make_T(R, t))

    def _read_png(self, path: Path, dtype: type, channels: int) -> np.ndarray:
        if not path.is_file():
            raise BopFormatError(f"{path}: image file is missing")
        flags = cv2.IMREAD_UNCHANGED
        image = cv2.imread(str(path), flags)
        if image is None:
            raise BopFormatError(f"{path}: cannot be decoded as an image")
        got_channels = 1 if image.ndim == 2 else image.shape[2]
        if image.dtype != dtype or got_channels != channels:
            raise BopFormatError(
                f"{path}: {image.dtype} with {got_channels} channel(s); expected {np.dtype(dtype)} with {channels}"
            )
        return image

    def _mask(self, scene_id: int, im_id: int, gt_id: int, kind: str) -> np.ndarray:
        path = self.scene_dir(scene_id) / kind / f"{im_id:06d}_{gt_id:06d}.png"
        return self._read_png(path, np.uint8, 1) > 0

    def gt(self, scene_id: int, im_id: int, masks: bool = True) -> list[InstanceGT]:
        """Ground truth of every instance (list index = gt_id).

        With ``masks=False`` the PNGs are not read and ``mask_full``/``mask_visib`` are
        empty (0, 0) arrays: use it when only poses and counts are needed.
        """
        raw = self._check_image(scene_id, im_id)
        sdir = self.scene_dir(scene_id)
        names = {k: v.name for k, v in self.models_info.items()} if (self.root / "models" / _MODELS_INFO).is_file() else {}
        out = []
        for gt_id, (gt, info) in enumerate(zip(raw.gt[im_id], raw.gt_info[im_id], strict=True)):
            gt_path, info_path = sdir / "scene_gt.json", sdir / "scene_gt_info.json"
            try:
                obj_id = int(gt["obj_id"])
                R = _matrix(gt["cam_R_m2c"], (3, 3), gt_path, f"image {im_id} gt {gt_id} cam_R_m2c")
                t = _matrix(gt["cam_t_m2c"], (3,), gt_path, f"image {im_id} gt {gt_id} cam_t_m2c")
            except KeyError as exc:
                raise BopFormatError(f"{gt_path}: image {im_id} gt {gt_id} lacks {exc.args[0]!r}") from None
            try:
                counts = {k: int(info[k]) for k in ("px_count_all", "px_count_valid", "px_count_visib")}
                visib = float(info["visib_fract"])
                bbox_obj = tuple(int(v) for v in info["bbox_obj"])
                bbox_visib = tuple(int(v) for v in info["bbox_visib"])
            except KeyError as exc:
                raise BopFormatError(f"{info_path}: image {im_id} gt {gt_id} lacks {exc.args[0]!r}") from None
            if len(bbox_obj) != 4 or len(bbox_visib) != 4:
                raise BopFormatError(f"{info_path}: image {im_id} gt {gt_id} bboxes must be [x, y, w, h]")
            if masks:
                mask_full = self._mask(scene_id, im_id, gt_id, "mask")
                mask_visib = self._mask(scene_id, im_id, gt_id, "mask_visib")
            else:
                mask_full = mask_visib = np.zeros((0, 0), dtype=bool)
            out.append(
                InstanceGT(
                    obj_id=obj_id,
                    R_cam_obj=R,
                    t_cam_obj_mm=t,
                    mask_full=mask_full,
                    mask_visib=mask_visib,
                    px_count_all=counts["px_count_all"],
                    px_count_valid=counts["px_count_valid"],
                    px_count_visib=counts["px_count_visib"],
                    visib_fract=visib,
                    bbox_obj=bbox_obj,
                    bbox_visib=bbox_visib,
                    name=names.get(obj_id, ""),
                )
            )
        return out

    def rgb(self, scene_id: int, im_id: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB (from rgb/ PNG or JPEG, or gray/ replicated to three channels)."""
        self._check_image(scene_id, im_id)
        sdir = self.scene_dir(scene_id)
        for sub, ext in (("rgb", "png"), ("rgb", "jpg"), ("gray", "png"), ("gray", "tif")):
            path = sdir / sub / f"{im_id:06d}.{ext}"
            if path.is_file():
                image = cv2.imread(str(path), cv2.IMREAD_COLOR)
                if image is None:
                    raise BopFormatError(f"{path}: cannot be decoded as an image")
                return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        raise BopFormatError(f"{sdir / 'rgb' / f'{im_id:06d}.png'}: image file is missing")

    def depth_m(self, scene_id: int, im_id: int) -> np.ndarray:
        """(H, W) float32 z-depth in metres (0 = invalid) from the uint16 depth PNG."""
        _, depth_scale = self.camera(scene_id, im_id)
        path = self.scene_dir(scene_id) / "depth" / f"{im_id:06d}.png"
        raw = self._read_png(path, np.uint16, 1)
        return (raw.astype(np.float64) * depth_scale / 1000.0).astype(np.float32)

    def depth_to_pose_ratio(self, scene_id: int, im_id: int) -> float | None:
        """Median over the image's instances of (median depth of its visible pixels) / GT ``t_z``.

        About 1 (0.6-1.6 for large objects close by) when depth and ground-truth poses agree;
        10 or 0.1 when ``depth_scale`` is off by 10x. None when no instance has 10 valid pixels.
        """
        try:
            depth_mm = self.depth_m(scene_id, im_id).astype(np.float64) * 1000.0
            instances = self.gt(scene_id, im_id, masks=True)
        except BopFormatError:  # no depth or no masks: nothing to compare (the readers report it)
            return None
        ratios = []
        for inst in instances:
            values = depth_mm[inst.mask_visib] if inst.mask_visib.shape == depth_mm.shape else np.zeros(0)
            values = values[np.isfinite(values) & (values > 0)]
            t_z = float(inst.t_cam_obj_mm[2])
            if len(values) >= 10 and t_z > 0:
                ratios.append(float(np.median(values)) / t_z)
        return float(np.median(ratios)) if ratios else None

    def check_depth_scale(self, scene_id: int, im_id: int) -> None:
        """Raise ``BopFormatError`` when the image's depth disagrees with its ground-truth poses
        by more than 2x (``depth_to_pose_ratio``): a wrong ``depth_scale`` in scene_camera.json
        (BOP: depth PNG x depth_scale = mm) would put every estimate 10x too far or too near."""
        ratio = self.depth_to_pose_ratio(scene_id, im_id)
        if ratio is None or 0.5 <= ratio <= 2.0:
            return
        _, depth_scale = self.camera(scene_id, im_id)
        raise BopFormatError(
            f"{self.scene_dir(scene_id) / 'scene_camera.json'}: image {im_id}: the depth PNG x depth_scale "
            f"({depth_scale:g}) puts the objects at {ratio:.3g}x their ground-truth distance (cam_t_m2c, mm); "
            f"depth_scale should probably be {depth_scale / ratio:.3g} (depth PNG x depth_scale = mm)"
        )

    def load_frame(self, scene_id: int, im_id: int) -> Frame:
        """The whole image as a ``Frame``: RGB-D, K, camera pose, instances with masks, meta.

        ``segmentation`` is rebuilt from the visible masks (instance index, -1 elsewhere).
        """
        K, _ = self.camera(scene_id, im_id)
        rgb = self.rgb(scene_id, im_id)
        depth = self.depth_m(scene_id, im_id)
        instances = tuple(self.gt(scene_id, im_id, masks=True))
        segmentation = np.full(rgb.shape[:2], -1, dtype=np.int32)
        for index, inst in enumerate(instances):
            if inst.mask_visib.shape != segmentation.shape:
                raise BopFormatError(
                    f"{self.scene_dir(scene_id)}: image {im_id} gt {index} mask is {inst.mask_visib.shape}, "
                    f"the image is {segmentation.shape}"
                )
            segmentation[inst.mask_visib] = index
        meta = self.image_meta(scene_id, im_id)
        target = meta.get("target_gt_id")
        target_index = int(target) if isinstance(target, int) and 0 <= target < len(instances) else None
        T_world_cam = self.T_world_cam(scene_id, im_id)
        return Frame(
            rgb=rgb,
            depth_m=depth,
            segmentation=segmentation,
            K=K,
            T_world_cam=T_world_cam,
            instances=instances,
            target_index=target_index,
            meta=meta,
        )

    def image_meta(self, scene_id: int, im_id: int) -> dict[str, Any]:
        """This project's per-image occlusion record (target_gt_id, target_obj_id,
        requested_visibility, achieved_visib_fract, in_band, meta); {} for official BOP data."""
        raw = self._check_image(scene_id, im_id)
        return dict(raw.occlusion.get(im_id, {}))

    def targets(self, preset: str = "bop19") -> list[Target]:
        """Targets of a preset (see ``TARGET_PRESETS``), restricted to committed images.

        ``"bop19"``: visib_fract >= 0.1; ``"all"``: every instance with a visible pixel;
        ``"occlusion"``: each image's occlusion target only.
        """
        if preset not in TARGET_PRESETS:
            raise BopFormatError(f"targets preset {preset!r} is unknown; choose one of {sorted(TARGET_PRESETS)}")
        path = self.root / TARGET_PRESETS[preset]
        content = _load_json(path)
        if not isinstance(content, list):
            raise BopFormatError(f"{path}: top level is {type(content).__name__}; expected a list of targets")
        listed = {s: set(self.image_ids(s)) for s in self.scene_ids()}
        out = []
        for i, entry in enumerate(content):
            try:
                target = Target(
                    scene_id=int(entry["scene_id"]),
                    im_id=int(entry["im_id"]),
                    obj_id=int(entry["obj_id"]),
                    inst_count=int(entry["inst_count"]),
                )
            except (KeyError, TypeError, ValueError):
                raise BopFormatError(
                    f"{path}: entry {i} needs integer scene_id, im_id, obj_id, inst_count; got {entry!r}"
                ) from None
            # An interrupted run may have indexed targets of images not yet committed.
            if target.im_id in listed.get(target.scene_id, ()):
                out.append(target)
        return out
