"""Reading and writing the files of a BOP dataset (see bop_toolkit ``docs/bop_datasets_format.md``).

Every reader validates what it returns and raises ``BopFormatError`` naming the file and the field.
Writers are atomic: a temporary file in the same folder, then a rename.
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from patchvote.errors import BopFormatError, CheckpointError, MeshError
from patchvote.geometry.mesh import Mesh, load_mesh

__all__ = [
    "Camera", "ModelInfo", "SceneCamera", "GtPose", "GtInfo",
    "atomic_write", "load_json", "save_json",
    "load_camera", "save_camera", "load_models_info", "save_models_info",
    "load_scene_camera", "save_scene_camera", "load_scene_gt", "save_scene_gt",
    "load_scene_gt_info", "save_scene_gt_info", "load_test_targets", "save_test_targets",
    "load_depth", "save_depth", "load_mask", "save_mask", "load_rgb", "save_rgb", "load_model",
    "MODEL_DIAMETER_MM", "DEPTH_RANGE_MM", "likely_unit", "check_model_diameter",
]

MODEL_DIAMETER_MM = (5.0, 5000.0)  # an object's diameter that a CAD model in mm plausibly has
DEPTH_RANGE_MM = (50.0, 20000.0)  # the depth a camera plausibly measures
UNITS = (("metres", 1000.0), ("centimetres", 10.0), ("0.1 mm", 0.1), ("micrometres", 0.001))  # name, x to mm


# ---------------------------------------------------------------------------------------------- records
@dataclass(frozen=True)
class Camera:
    """Dataset-level camera (camera.json). K (3, 3); width, height px; depth_scale: PNG value x scale = mm."""

    K: np.ndarray
    width: int
    height: int
    depth_scale: float = 1.0


@dataclass(frozen=True)
class ModelInfo:
    """One entry of models_info.json. Lengths in mm.

    symmetries_discrete: list of (4, 4) T_m2m; symmetries_continuous: list of (axis (3,), offset (3,) mm).
    """

    diameter: float
    min: np.ndarray
    size: np.ndarray
    symmetries_discrete: tuple[np.ndarray, ...] = ()
    symmetries_continuous: tuple[tuple[np.ndarray, np.ndarray], ...] = ()

    @property
    def symmetric(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)

    def symmetry_transforms(self, max_step: float = 0.01) -> np.ndarray:
        """All symmetry transformations T_m2m, identity first, as bop_toolkit's
        ``get_symmetry_transformations``: each discrete one combined with each continuous rotation,
        discretised so that the point farthest from the axis moves at most ``max_step`` x diameter
        between consecutive steps. Returns: (S, 4, 4)."""
        disc = [np.eye(4)] + [np.asarray(s, dtype=np.float64) for s in self.symmetries_discrete]
        cont = [np.eye(4)]
        for axis, offset in self.symmetries_continuous:
            steps = int(np.ceil(np.pi / max_step))
            axis = axis / np.linalg.norm(axis)
            for i in range(1, steps):
                a = 2 * np.pi * i / steps
                K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
                R = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, offset - R @ offset
                cont.append(T)
        return np.stack([c @ d for d in disc for c in cont])

    def scaled(self, s: float) -> "ModelInfo":
        """The entry of the model scaled by ``s`` (lengths and symmetry offsets; rotations unchanged)."""
        disc = []
        for T in self.symmetries_discrete:
            T = np.array(T, dtype=np.float64)
            T[:3, 3] *= s
            disc.append(T)
        return ModelInfo(self.diameter * s, self.min * s, self.size * s, tuple(disc),
                         tuple((axis, offset * s) for axis, offset in self.symmetries_continuous))


@dataclass(frozen=True)
class SceneCamera:
    """One image's entry of scene_camera.json. K (3, 3); depth_scale; optional world-to-camera pose."""

    K: np.ndarray
    depth_scale: float = 1.0
    R_w2c: np.ndarray | None = None
    t_w2c: np.ndarray | None = None


@dataclass(frozen=True)
class GtPose:
    """One instance of scene_gt.json: obj_id and its pose, R (3, 3), t (3,) mm (model to camera)."""

    obj_id: int
    R: np.ndarray
    t: np.ndarray

    @property
    def T_m2c(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T


@dataclass(frozen=True)
class GtInfo:
    """One instance of scene_gt_info.json. Boxes are (x, y, w, h) px; -1 boxes when invisible."""

    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float


# ------------------------------------------------------------------------------------------ primitives
_UMASK = os.umask(0o022)  # read once at import (os.umask can only be read by setting it)
os.umask(_UMASK)


def read_safetensors(path: str | Path, what: str) -> tuple[dict, dict[str, str]]:
    """A safetensors file's tensors (by name, torch) and metadata. Raises CheckpointError naming the
    file and ``what`` it should hold when it cannot be read."""
    from safetensors import SafetensorError, safe_open
    from safetensors.torch import load_file

    try:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
        return load_file(str(path)), meta
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: unreadable {what} ({e})") from None


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp's 0600 -> what a plain open() would have given
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_json(path: str | Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(path, "file not found")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BopFormatError(path, f"not valid JSON ({e})") from None


def save_json(path: str | Path, data: Any) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n"))


def _mapping(data: Any, path: Path, what: str) -> dict:
    if not isinstance(data, dict):
        raise BopFormatError(path, f"expected a JSON object mapping {what}, got {type(data).__name__}")
    return data


def _int_key(key: str, path: Path) -> int:
    try:
        return int(key)
    except ValueError:
        raise BopFormatError(path, f"expected an integer id as key, got '{key}'") from None


def _number(d: dict, key: str, path: Path, where: str, default: Any = ...) -> float:
    if key not in d:
        if default is not ...:
            return default
        raise BopFormatError(path, "missing", f"{where}{key}")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise BopFormatError(path, f"expected a finite number, got {v!r}", f"{where}{key}")
    return float(v)


def _array(d: dict, key: str, path: Path, where: str, n: int, optional: bool = False) -> np.ndarray | None:
    if key not in d:
        if optional:
            return None
        raise BopFormatError(path, "missing", f"{where}{key}")
    v = d[key]
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise BopFormatError(path, f"expected a list of {n} numbers, got {v!r}", f"{where}{key}") from None
    if a.size != n or not isinstance(v, list):
        raise BopFormatError(path, f"expected a list of {n} numbers, got {a.size}", f"{where}{key}")
    if not np.all(np.isfinite(a)):
        raise BopFormatError(path, "contains non-finite values", f"{where}{key}")
    return a


def _depth_scale(d: dict, path: Path, where: str) -> float:
    scale = _number(d, "depth_scale", path, where, 1.0)
    if scale <= 0:
        raise BopFormatError(path, f"expected a positive number (depth PNG value x depth_scale = mm), got {scale:g}",
                             f"{where}depth_scale")
    return scale


def _floats(a: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=np.float64).reshape(-1)]


def likely_unit(value_mm: float, limits: tuple[float, float], typical_mm: float) -> tuple[str, float] | None:
    """The unit a length read as ``value_mm`` was more likely written in: of ``UNITS``, the one whose
    factor brings it within ``limits`` (mm), nearest ``typical_mm`` on a log scale. Returns (name,
    factor to mm), or None when none does."""
    fits = [(abs(np.log(value_mm * f / typical_mm)), name, f) for name, f in UNITS
            if value_mm > 0 and limits[0] <= value_mm * f <= limits[1]]
    return min(fits)[1:] if fits else None


def check_model_diameter(diameter: float, path: str | Path, field: str) -> None:
    """Refuse a model diameter outside ``MODEL_DIAMETER_MM``: a model in other units than mm. Raises
    BopFormatError naming the likely unit and the fix."""
    lo, hi = MODEL_DIAMETER_MM
    if lo <= diameter <= hi:
        return
    unit = likely_unit(diameter, MODEL_DIAMETER_MM, 100.0)
    name, f = unit or ("other units than mm", lo / diameter if diameter < lo else hi / diameter)
    raise BopFormatError(path, f"a diameter of {diameter:.3g} mm is implausible for an object (expected {lo:g} mm to "
                               f"{hi / 1000:g} m): the model is likely in {name}" + (f" ({diameter * f:.3g} mm)" if unit else "")
                         + f". Rescale the model and models_info.json to mm, or train with --model-scale {f:g}", field)


# ------------------------------------------------------------------------------------------ camera.json
def load_camera(path: str | Path) -> Camera:
    path = Path(path)
    d = _mapping(load_json(path), path, "camera parameters")
    fx, fy, cx, cy = (_number(d, k, path, "") for k in ("fx", "fy", "cx", "cy"))
    if fx <= 0 or fy <= 0:
        raise BopFormatError(path, f"expected positive focal lengths, got fx={fx}, fy={fy}", "fx/fy")
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    w, h = (_number(d, k, path, "") for k in ("width", "height"))
    if w != int(w) or h != int(h) or w < 1 or h < 1:
        raise BopFormatError(path, f"expected positive integer image sizes, got width={w:g}, height={h:g}", "width/height")
    return Camera(K, int(w), int(h), _depth_scale(d, path, ""))


def save_camera(path: str | Path, cam: Camera) -> None:
    K = cam.K
    save_json(path, {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": float(cam.depth_scale),
                     "fx": float(K[0, 0]), "fy": float(K[1, 1]), "height": int(cam.height), "width": int(cam.width)})


# ------------------------------------------------------------------------------------ models_info.json
def load_models_info(path: str | Path, scale: float = 1.0) -> dict[int, ModelInfo]:
    """obj_id -> its entry, scaled by ``scale`` (a model in other units: the factor to mm), each
    diameter checked to be plausible in mm (``check_model_diameter``)."""
    path = Path(path)
    out = {}
    for key, d in _mapping(load_json(path), path, "object ids to model info").items():
        obj_id = _int_key(key, path)
        where = f"{key}."
        if not isinstance(d, dict):
            raise BopFormatError(path, f"expected an object, got {type(d).__name__}", key)
        diameter = _number(d, "diameter", path, where)
        if diameter <= 0:
            raise BopFormatError(path, f"expected a positive diameter, got {diameter}", f"{where}diameter")
        mins = np.array([_number(d, f"min_{a}", path, where, 0.0) for a in "xyz"])
        size = np.array([_number(d, f"size_{a}", path, where, 0.0) for a in "xyz"])
        disc = []
        for i, s in enumerate(d.get("symmetries_discrete", [])):
            disc.append(_array({"s": s}, "s", path, f"{where}symmetries_discrete[{i}]", 16).reshape(4, 4))
        cont = []
        for i, s in enumerate(d.get("symmetries_continuous", [])):
            w = f"{where}symmetries_continuous[{i}]."
            if not isinstance(s, dict):
                raise BopFormatError(path, "expected an object with 'axis' and 'offset'", w[:-1])
            cont.append((_array(s, "axis", path, w, 3), _array(s, "offset", path, w, 3)))
        out[obj_id] = ModelInfo(diameter, mins, size, tuple(disc), tuple(cont)).scaled(scale)
        check_model_diameter(out[obj_id].diameter, path, f"{where}diameter")
    return out


def save_models_info(path: str | Path, infos: dict[int, ModelInfo]) -> None:
    data = {}
    for obj_id, m in sorted(infos.items()):
        d = {"diameter": float(m.diameter)}
        d.update({f"min_{a}": float(v) for a, v in zip("xyz", m.min)})
        d.update({f"size_{a}": float(v) for a, v in zip("xyz", m.size)})
        if m.symmetries_discrete:
            d["symmetries_discrete"] = [_floats(s) for s in m.symmetries_discrete]
        if m.symmetries_continuous:
            d["symmetries_continuous"] = [{"axis": _floats(a), "offset": _floats(o)} for a, o in m.symmetries_continuous]
        data[str(obj_id)] = d
    save_json(path, data)


# ----------------------------------------------------------------------------------- scene_camera.json
def load_scene_camera(path: str | Path) -> dict[int, SceneCamera]:
    path = Path(path)
    out = {}
    for key, d in _mapping(load_json(path), path, "image ids to cameras").items():
        im_id = _int_key(key, path)
        if not isinstance(d, dict):
            raise BopFormatError(path, f"expected an object, got {type(d).__name__}", key)
        K = _array(d, "cam_K", path, f"{key}.", 9).reshape(3, 3)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise BopFormatError(path, "expected positive focal lengths", f"{key}.cam_K")
        R = _array(d, "cam_R_w2c", path, f"{key}.", 9, optional=True)
        t = _array(d, "cam_t_w2c", path, f"{key}.", 3, optional=True)
        out[im_id] = SceneCamera(K, _depth_scale(d, path, f"{key}."), None if R is None else R.reshape(3, 3), t)
    return out


def save_scene_camera(path: str | Path, cams: dict[int, SceneCamera]) -> None:
    data = {}
    for im_id, c in sorted(cams.items()):
        d = {"cam_K": _floats(c.K), "depth_scale": float(c.depth_scale)}
        if c.R_w2c is not None:
            d["cam_R_w2c"], d["cam_t_w2c"] = _floats(c.R_w2c), _floats(c.t_w2c)
        data[str(im_id)] = d
    save_json(path, data)


# --------------------------------------------------------------------------------------- scene_gt.json
def _instances(data: Any, path: Path) -> dict[int, list[dict]]:
    out = {}
    for key, lst in _mapping(data, path, "image ids to instance lists").items():
        im_id = _int_key(key, path)
        if not isinstance(lst, list) or not all(isinstance(x, dict) for x in lst):
            raise BopFormatError(path, "expected a list of objects", key)
        out[im_id] = lst
    return out


def load_scene_gt(path: str | Path) -> dict[int, list[GtPose]]:
    path = Path(path)
    out = {}
    for im_id, lst in _instances(load_json(path), path).items():
        poses = []
        for i, d in enumerate(lst):
            w = f"{im_id}[{i}]."
            R = _array(d, "cam_R_m2c", path, w, 9).reshape(3, 3)
            if abs(np.linalg.det(R) - 1) > 0.05:  # real annotations are orthonormal to ~1e-2
                raise BopFormatError(path, f"not a rotation matrix (det {np.linalg.det(R):.4f})", f"{w}cam_R_m2c")
            poses.append(GtPose(int(_number(d, "obj_id", path, w)), R, _array(d, "cam_t_m2c", path, w, 3)))
        out[im_id] = poses
    return out


def save_scene_gt(path: str | Path, gts: dict[int, list[GtPose]]) -> None:
    save_json(path, {str(k): [{"cam_R_m2c": _floats(g.R), "cam_t_m2c": _floats(g.t), "obj_id": int(g.obj_id)} for g in v]
                     for k, v in sorted(gts.items())})


def load_scene_gt_info(path: str | Path) -> dict[int, list[GtInfo]]:
    path = Path(path)
    out = {}
    for im_id, lst in _instances(load_json(path), path).items():
        infos = []
        for i, d in enumerate(lst):
            w = f"{im_id}[{i}]."
            boxes = [tuple(int(x) for x in _array(d, b, path, w, 4)) for b in ("bbox_obj", "bbox_visib")]
            counts = [int(_number(d, c, path, w)) for c in ("px_count_all", "px_count_valid", "px_count_visib")]
            infos.append(GtInfo(boxes[0], boxes[1], *counts, _number(d, "visib_fract", path, w)))
        out[im_id] = infos
    return out


def save_scene_gt_info(path: str | Path, infos: dict[int, list[GtInfo]]) -> None:
    save_json(path, {str(k): [{"bbox_obj": list(g.bbox_obj), "bbox_visib": list(g.bbox_visib),
                               "px_count_all": g.px_count_all, "px_count_valid": g.px_count_valid,
                               "px_count_visib": g.px_count_visib, "visib_fract": float(g.visib_fract)} for g in v]
                     for k, v in sorted(infos.items())})


# ---------------------------------------------------------------------------------- test targets (BOP19)
def load_test_targets(path: str | Path) -> list[dict[str, int]]:
    """Returns: list of {scene_id, im_id, obj_id, inst_count}."""
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, list):
        raise BopFormatError(path, f"expected a list of targets, got {type(data).__name__}")
    out = []
    for i, d in enumerate(data):
        if not isinstance(d, dict):
            raise BopFormatError(path, "expected an object", f"[{i}]")
        t = {k: _number(d, k, path, f"[{i}].") for k in ("scene_id", "im_id", "obj_id", "inst_count")}
        for k, v in t.items():
            if v != int(v) or v < (1 if k == "inst_count" else 0):
                raise BopFormatError(path, f"expected an integer >= {1 if k == 'inst_count' else 0}, got {v:g}", f"[{i}].{k}")
        out.append({k: int(v) for k, v in t.items()})
    return out


def save_test_targets(path: str | Path, targets: list[dict[str, int]]) -> None:
    save_json(path, [{k: int(t[k]) for k in ("im_id", "inst_count", "obj_id", "scene_id")} for t in targets])


# -------------------------------------------------------------------------------------------- images
def _read_image(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise BopFormatError(path, "image file not found")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise BopFormatError(path, "not a readable image")
    return img


def _write_image(path: str | Path, img: np.ndarray) -> None:
    path = Path(path)

    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), img):
            raise BopFormatError(path, "could not write image")

    atomic_write(path, write)


def load_depth(path: str | Path, depth_scale: float, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Returns: (H, W) float32 depth in mm (0 = missing). Checks a 16-bit single-channel PNG of ``shape``."""
    path = Path(path)
    if isinstance(depth_scale, bool) or not isinstance(depth_scale, (int, float)) or not depth_scale > 0 \
            or not np.isfinite(depth_scale):
        raise BopFormatError(path, f"depth_scale: expected a positive number (PNG value x depth_scale = mm), got {depth_scale!r}")
    img = _read_image(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_UNCHANGED)
    if img.ndim != 2 or img.dtype != np.uint16:
        raise BopFormatError(path, f"expected a single-channel 16-bit depth PNG, got {img.dtype} of shape {img.shape}")
    if shape is not None and img.shape != tuple(shape):
        raise BopFormatError(path, f"expected a depth image of shape {tuple(shape)}, got {img.shape}")
    depth = img.astype(np.float32) * np.float32(depth_scale)
    _check_depth_range(depth, depth_scale, path)
    return depth


def _check_depth_range(depth: np.ndarray, depth_scale: float, path: Path) -> None:
    """Refuse a depth image whose valid pixels lie mostly outside ``DEPTH_RANGE_MM``: a depth_scale
    that does not give mm. Names the likely unit and the depth_scale that would."""
    valid = depth[depth > 0]
    lo, hi = DEPTH_RANGE_MM
    if valid.size == 0 or np.mean((valid >= lo) & (valid <= hi)) >= 0.5:
        return
    median = float(np.median(valid))
    unit = likely_unit(median, DEPTH_RANGE_MM, 1000.0)
    guess = (f"PNG value x depth_scale is likely in {unit[0]}, not mm: depth_scale {depth_scale * unit[1]:g} would "
             f"give mm" if unit else "no depth_scale off by a power of ten fits")
    raise BopFormatError(path, f"most valid depths lie outside {lo:g} mm - {hi / 1000:g} m (median {median:.3g} mm with "
                               f"depth_scale {depth_scale:g}): {guess}; fix depth_scale in camera.json or "
                               f"scene_camera.json (PNG value x depth_scale = mm)")


def save_depth(path: str | Path, depth_mm: np.ndarray, depth_scale: float) -> None:
    """Args: depth_mm (H, W) mm, 0 or non-finite = missing; written as uint16 = round(mm / depth_scale)."""
    d = np.nan_to_num(np.asarray(depth_mm, dtype=np.float64) / depth_scale, nan=0.0, posinf=0.0, neginf=0.0)
    if d.max(initial=0) > 65535:
        raise BopFormatError(path, f"depth {d.max() * depth_scale:.0f} mm does not fit uint16 with depth_scale {depth_scale}")
    _write_image(path, np.round(d).astype(np.uint16))


def load_mask(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A single-channel 8- or 16-bit mask image, non-zero = object (0/1, 0/255 and 0/65535 alike).
    Returns: (H, W) bool."""
    path = Path(path)
    img = _read_image(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        channels = 1 if img.ndim == 2 else img.shape[2]
        raise BopFormatError(path, f"expected a single-channel 8- or 16-bit mask (non-zero = object), got "
                                   f"{channels} channel(s) of {img.dtype}")
    if shape is not None and img.shape != tuple(shape):
        raise BopFormatError(path, f"expected a mask of shape {tuple(shape)}, got {img.shape}")
    return img > 0


def save_mask(path: str | Path, mask: np.ndarray) -> None:
    _write_image(path, np.asarray(mask, dtype=np.uint8) * 255)


def load_rgb(path: str | Path) -> np.ndarray:
    """Returns: (H, W, 3) uint8 RGB."""
    img = _read_image(Path(path), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def save_rgb(path: str | Path, rgb: np.ndarray) -> None:
    """Args: rgb (H, W, 3) uint8 RGB; png or jpg by the suffix."""
    _write_image(path, cv2.cvtColor(np.asarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR))


def load_model(path: str | Path, info: ModelInfo | None = None, scale: float = 1.0) -> Mesh:
    """A BOP object model (PLY, mm, with normals and colours when present), its vertices scaled by
    ``scale`` (a model in other units: the factor to mm). With ``info`` (its models_info entry, in mm),
    the mesh's size must agree with its diameter. Raises BopFormatError."""
    try:
        mesh = load_mesh(path)
    except MeshError as e:
        raise BopFormatError(path, str(e).split(": ", 1)[-1]) from None
    if scale != 1.0:
        mesh = Mesh(mesh.vertices * scale, mesh.faces, mesh.vertex_normals, mesh.vertex_colors)
    if info is not None:
        box = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))  # between 1 and sqrt(3) diameters
        if not 0.2 * info.diameter <= box <= 5 * info.diameter:
            ratio = box / info.diameter
            raise BopFormatError(path, f"the mesh spans {box:.3g} mm ({ratio:.3g}x its models_info diameter "
                                       f"{info.diameter:.3g} mm): the mesh and models_info.json are in different "
                                       f"units; rescale the mesh to mm" + (f" (--model-scale {scale:g} is applied to both)"
                                                                           if scale != 1.0 else ""))
    return mesh
