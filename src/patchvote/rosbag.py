"""ROS bags in, poses out (``patchvote estimate-bag``), with the pure-Python ``rosbags`` library: no ROS
install is needed.

Input: a ROS 2 bag (a rosbag2 folder, MCAP or sqlite3) or a ROS 1 ``.bag`` holding ``sensor_msgs/Image``
depth, its ``sensor_msgs/CameraInfo`` and optionally colour. Depth encodings: ``16UC1`` (or ``mono16``),
millimetres, and ``32FC1``, metres (NaN or 0 = missing). Colour: ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``.

Frames (:class:`BagFrames`): one per depth image, numbered in the order of its topic from 0, stamped by
its header. Its intrinsics are K of the camera_info nearest by header stamp (the image is taken as
rectified; the distortion is not applied), which must have the depth image's size. With a colour topic,
its colour image is the nearest by header stamp within ``tolerance_s``; depth images without one are left
out. Colour needs registered depth: the depth image must have the colour image's size and frame_id
(a driver's aligned-depth topic, e.g. ``/camera/aligned_depth_to_color/image_raw``), else it is refused.
Every message is checked before anything is written.

Output (:func:`estimate_bag`), in OUT/:
- ``poses.jsonl``: one line a frame, written as each frame is done: ``{"frame", "stamp": {"sec",
  "nanosec"}, "frame_id", "poses": [{"obj_id", "score", "cam_R_m2c" (9, row-major), "cam_t_m2c" (3, mm)}],
  "skipped": [{"obj_id", "reason"}], "seconds"}``. It is the record of the frames done: a killed run
  resumes with the frames it lacks (a torn last line is dropped), so no frame is estimated twice, and a
  frame whose estimation raised (a segment of a size no depth in mm can give) is left out and retried;
  ``run.json`` beside it says what made it, and a run made otherwise is refused rather than mixed in.
- ``bag/``: a rosbag2 (MCAP) written from poses.jsonl at the end, in place of any earlier one: per object
  ``/patchvote/obj_XXXXXX/poses`` (``geometry_msgs/PoseArray``, one message a frame, empty when the
  object was not found) and ``/patchvote/detections`` (``vision_msgs/Detection3DArray``: class_id the
  object id, score, pose, the model's bounding box), stamped like the depth image, in its frame_id;
  metres and quaternions (x, y, z, w) as ROS has them.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from patchvote.bop.dataset import Frame
from patchvote.bop.io import atomic_write, save_json
from patchvote.errors import BagError, ConfigError, PatchvoteError
from patchvote.geometry.camera import check_K

__all__ = ["Topics", "BagFrame", "BagFrames", "depth_mm", "colour_rgb", "pose_typestore", "write_frames_bag",
           "write_pose_bag", "read_pose_log", "estimate_bag", "BagSummary", "POSES_TOPIC", "DETECTIONS_TOPIC"]

IMAGE, CAMERA_INFO = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"
DEPTH_SCALE = {"16UC1": (np.uint16, 1.0), "mono16": (np.uint16, 1.0), "32FC1": (np.float32, 1000.0)}  # -> mm
COLOUR = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True)}  # channels, BGR order
POSES_TOPIC = "/patchvote/obj_{:06d}/poses"
DETECTIONS_TOPIC = "/patchvote/detections"

# vision_msgs 4.x (ROS 2 Humble and later), which rosbags' typestores lack: registered for the output bag.
VISION_MSGS = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "vision_msgs/ObjectHypothesis hypothesis\n"
                                                "geometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
                                   "vision_msgs/BoundingBox3D bbox\nstring id\n",
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n",
}


@dataclass(frozen=True)
class Topics:
    """The input topics: depth (sensor_msgs/Image), its camera_info (sensor_msgs/CameraInfo), and
    colour (sensor_msgs/Image) or None."""

    depth: str
    camera_info: str
    rgb: str | None = None


@dataclass(frozen=True)
class BagFrame:
    """One frame of a bag. index: the depth image's position on its topic; stamp_ns: its header stamp;
    frame_id: its header frame_id; K (3, 3); depth (H, W) float32 mm, 0 = missing; rgb (H, W, 3) uint8
    or None."""

    index: int
    stamp_ns: int
    frame_id: str
    K: np.ndarray
    depth: np.ndarray
    rgb: np.ndarray | None


def _stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _pixels(msg, dtype, channels: int, where: str) -> np.ndarray:
    """The image of a sensor_msgs/Image as (H, W) or (H, W, C) of ``dtype``, rows cut from ``step``."""
    dtype = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = msg.width * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.step < row or len(data) < msg.step * msg.height:
        raise BagError(f"{where}: {len(data)} bytes of data and step {msg.step} do not hold a {msg.width}x"
                       f"{msg.height} {msg.encoding} image (field 'step': at least {row})")
    rows = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    img = np.ascontiguousarray(rows).view(dtype).reshape(msg.height, msg.width, channels)
    return (img[..., 0] if channels == 1 else img).astype(dtype.newbyteorder("="))


def depth_mm(msg, where: str) -> np.ndarray:
    """A depth sensor_msgs/Image -> (H, W) float32 mm, 0 where missing. Raises BagError naming ``where``
    for an encoding other than 16UC1 / mono16 (mm) or 32FC1 (m)."""
    if msg.encoding not in DEPTH_SCALE:
        raise BagError(f"{where}: field 'encoding' is '{msg.encoding}': expected a depth image, 16UC1 (mm) or "
                       f"32FC1 (m)" + (" (a colour image? check --depth-topic)" if msg.encoding in COLOUR else ""))
    dtype, scale = DEPTH_SCALE[msg.encoding]
    d = _pixels(msg, dtype, 1, where).astype(np.float64) * scale
    d[~np.isfinite(d) | (d < 0)] = 0
    return d.astype(np.float32)


def colour_rgb(msg, where: str) -> np.ndarray:
    """A colour sensor_msgs/Image -> (H, W, 3) uint8 RGB. Raises BagError naming ``where`` for an
    encoding other than rgb8, bgr8, rgba8, bgra8."""
    if msg.encoding not in COLOUR:
        raise BagError(f"{where}: field 'encoding' is '{msg.encoding}': expected a colour image, one of "
                       f"{', '.join(COLOUR)}")
    channels, bgr = COLOUR[msg.encoding]
    img = _pixels(msg, np.uint8, channels, where)[..., :3]
    return np.ascontiguousarray(img[..., ::-1] if bgr else img)


def _K(msg, where: str) -> np.ndarray:
    k = getattr(msg, "k", None)  # ROS 2 field name; ROS 1's is K
    k = np.asarray(k if k is not None else msg.K, dtype=np.float64)
    if k.size != 9:
        raise BagError(f"{where}: field 'k' has {k.size} values, expected 9 (a 3x3 matrix)")
    return k.reshape(3, 3)


class _Seen(NamedTuple):
    """What the frames need of a message: its size, header and, for a camera_info, K."""

    width: int
    height: int
    stamp_ns: int
    frame_id: str
    K: np.ndarray | None


@dataclass(frozen=True)
class _Ref:
    index: int
    stamp_ns: int
    frame_id: str
    K: np.ndarray
    rgb: int | None  # position of its colour image on the colour topic


class BagFrames:
    """The frames of a bag (see the module's docstring), checked on opening: every depth, camera_info
    and colour message is read once, so that a bad topic, type, encoding, size or a missing camera_info
    raises BagError before anything is estimated or written. ``len()``: the frames; ``unpaired``: depth
    images left out for want of a colour image within ``tolerance_s``."""

    def __init__(self, path: str | Path, topics: Topics, tolerance_s: float = 0.02):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path, self.topics = Path(path), topics
        if not self.path.exists():
            raise BagError(f"{self.path}: bag not found (a rosbag2 folder, an .mcap/.db3 file's folder or a ROS 1 .bag)")
        if tolerance_s < 0:
            raise ConfigError(f"--sync-tolerance: expected a non-negative number of seconds, got {tolerance_s}")
        self._open = lambda: AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        wanted = {"--depth-topic": (topics.depth, IMAGE), "--camera-info-topic": (topics.camera_info, CAMERA_INFO)}
        if topics.rgb:
            wanted["--rgb-topic"] = (topics.rgb, IMAGE)
        try:
            with self._open() as reader:
                self._connections(reader, wanted)
                depth = self._scan(reader, topics.depth, depth_mm)
                infos = self._scan(reader, topics.camera_info, _K)
                rgbs = self._scan(reader, topics.rgb, colour_rgb) if topics.rgb else []
        except BagError:
            raise
        except Exception as e:  # rosbags' own errors: not a bag, a torn file, an unknown storage plugin
            raise BagError(f"{self.path}: cannot read the bag: {type(e).__name__}: {e}") from None
        if not depth:
            raise BagError(f"{self.path}: topic {topics.depth} (--depth-topic) has no message")
        if not infos:
            raise BagError(f"{self.path}: topic {topics.camera_info} (--camera-info-topic) has no message: the "
                           f"depth images' intrinsics are needed (record the camera_info topic too)")
        info_stamps = np.array([x.stamp_ns for x in infos])
        rgb_stamps = np.array([x.stamp_ns for x in rgbs])
        self.frames: list[_Ref] = []
        self.unpaired = 0
        for i, (w, h, stamp, frame_id, _) in enumerate(depth):
            where = f"{self.path}: topic {topics.depth}: message {i}"
            iw, ih, _, info_frame, K = infos[int(np.argmin(np.abs(info_stamps - stamp)))]
            if (iw, ih) != (w, h):
                raise BagError(f"{where}: a {w}x{h} image, but its camera_info on {topics.camera_info} is {iw}x{ih} "
                               f"(fields 'width', 'height'): give the depth image's own camera_info topic")
            if info_frame and frame_id and info_frame != frame_id:
                raise BagError(f"{where}: frame_id '{frame_id}', but its camera_info on {topics.camera_info} is of "
                               f"'{info_frame}': give the depth image's own camera_info topic")
            K = check_K(K, (h, w), where=f"{self.path}: topic {topics.camera_info}: field 'k'")
            j = None
            if topics.rgb:
                if not len(rgb_stamps):
                    raise BagError(f"{self.path}: topic {topics.rgb} (--rgb-topic) has no message")
                j = int(np.argmin(np.abs(rgb_stamps - stamp)))
                if abs(int(rgb_stamps[j]) - stamp) > tolerance_s * 1e9:
                    self.unpaired += 1
                    continue
                cw, ch, _, rgb_frame, _ = rgbs[j]
                if (cw, ch) != (w, h) or (rgb_frame and frame_id and rgb_frame != frame_id):
                    raise BagError(f"{where}: the depth is not registered to the colour image on {topics.rgb}: depth "
                                   f"{w}x{h} in frame '{frame_id}', colour {cw}x{ch} in frame '{rgb_frame}'. Record "
                                   f"the driver's depth aligned to colour (e.g. /camera/aligned_depth_to_color/"
                                   f"image_raw), or leave --rgb-topic out to use the depth alone")
            self.frames.append(_Ref(i, stamp, frame_id, K, j))
        if not self.frames:
            raise BagError(f"{self.path}: no depth image on {topics.depth} has a colour image on {topics.rgb} within "
                           f"{tolerance_s} s (--sync-tolerance)")

    def _connections(self, reader, wanted: dict[str, tuple[str, str]]) -> None:
        have = {c.topic: c.msgtype for c in reader.connections}
        for flag, (topic, msgtype) in wanted.items():
            if topic not in have:
                listed = ", ".join(f"{t} ({m})" for t, m in sorted(have.items()))
                raise BagError(f"{self.path}: no topic {topic} ({flag}); the bag has: {listed or 'no topic'}")
            if have[topic].replace("/msg/", "/") != msgtype.replace("/msg/", "/"):
                raise BagError(f"{self.path}: topic {topic} ({flag}) holds {have[topic]} messages, expected {msgtype}")

    def _scan(self, reader, topic: str, decode) -> list[_Seen]:
        """Each message of ``topic``, decoded (to check it) by ``decode(msg, where)``; only a K is kept."""
        out = []
        for i, (c, _, raw) in enumerate(reader.messages(connections=[c for c in reader.connections if c.topic == topic])):
            msg = reader.deserialize(raw, c.msgtype)
            value = decode(msg, f"{self.path}: topic {topic}: message {i}")
            out.append(_Seen(msg.width, msg.height, _stamp_ns(msg), msg.header.frame_id, value if decode is _K else None))
        return out

    def __len__(self) -> int:
        return len(self.frames)

    def read(self, skip: set[int] = frozenset()) -> Iterator[BagFrame]:
        """The frames whose index is not in ``skip``, decoded, in the order their messages lie in the bag."""
        todo = {f.index: f for f in self.frames if f.index not in skip}
        need_rgb: dict[int, int] = {}  # colour image -> frames still waiting for it
        for f in todo.values():
            if f.rgb is not None:
                need_rgb[f.rgb] = need_rgb.get(f.rgb, 0) + 1
        depths: dict[int, np.ndarray] = {}
        rgbs: dict[int, np.ndarray] = {}
        seen = {self.topics.depth: -1, self.topics.rgb: -1}
        with self._open() as reader:
            conns = [c for c in reader.connections if c.topic in seen]
            for c, _, raw in reader.messages(connections=conns):
                seen[c.topic] += 1
                n = seen[c.topic]
                where = f"{self.path}: topic {c.topic}: message {n}"
                if c.topic == self.topics.depth and n in todo:
                    depths[n] = depth_mm(reader.deserialize(raw, c.msgtype), where)
                elif c.topic == self.topics.rgb and n in need_rgb:
                    rgbs[n] = colour_rgb(reader.deserialize(raw, c.msgtype), where)
                for i in [i for i in depths if todo[i].rgb is None or todo[i].rgb in rgbs]:
                    f = todo[i]
                    rgb = None
                    if f.rgb is not None:
                        rgb = rgbs[f.rgb]
                        need_rgb[f.rgb] -= 1
                        if not need_rgb[f.rgb]:
                            del rgbs[f.rgb]
                    yield BagFrame(f.index, f.stamp_ns, f.frame_id, f.K, depths.pop(i), rgb)


# ---------------------------------------------------------------------------------------------- writing
def pose_typestore():
    """ROS 2 Humble's message types with vision_msgs' Detection3DArray and what it holds."""
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _fresh(path: Path) -> Path:
    """Where a bag for ``path`` is written until whole: a folder of the same name (rosbags names the
    storage file after it) inside a hidden one beside ``path``."""
    hidden = path.with_name(f".{path.name}.partial")
    shutil.rmtree(hidden, ignore_errors=True)
    hidden.mkdir(parents=True)
    return hidden / path.name


def _replace(tmp: Path, path: Path) -> None:
    if path.exists():
        shutil.rmtree(path)
    os.replace(tmp, path)
    tmp.parent.rmdir()


def write_frames_bag(path: str | Path, frames: list[tuple[int, np.ndarray, np.ndarray, np.ndarray | None]],
                     topics: Topics, frame_id: str) -> Path:
    """Write frames as a rosbag2 (MCAP) folder: per frame (stamp_ns, depth (H, W) mm -> 16UC1, K (3, 3),
    rgb (H, W, 3) uint8 RGB or None -> rgb8) on ``topics``, all in ``frame_id`` (registered depth).
    Replaces an existing bag at ``path``. Returns: path."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    path = Path(path)
    store = pose_typestore()
    T = store.types
    tmp = _fresh(path)
    with Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {t: w.add_connection(t, m, typestore=store) for t, m in
                 [(topics.depth, IMAGE), (topics.camera_info, CAMERA_INFO)] + ([(topics.rgb, IMAGE)] if topics.rgb else [])}
        for stamp, depth, K, rgb in frames:
            h, w_ = depth.shape
            header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 10**9,
                                                                                    nanosec=stamp % 10**9), frame_id=frame_id)
            d16 = np.round(depth).astype("<u2")
            msgs = [(topics.depth, T[IMAGE](header=header, height=h, width=w_, encoding="16UC1", is_bigendian=0,
                                             step=2 * w_, data=d16.view(np.uint8).reshape(-1)))]
            P = np.hstack([K, np.zeros((3, 1))])
            msgs.append((topics.camera_info, T[CAMERA_INFO](
                header=header, height=h, width=w_, distortion_model="plumb_bob", d=np.zeros(5), k=K.reshape(-1).astype(float),
                r=np.eye(3).reshape(-1), p=P.reshape(-1), binning_x=0, binning_y=0,
                roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))))
            if topics.rgb and rgb is not None:
                msgs.append((topics.rgb, T[IMAGE](header=header, height=h, width=w_, encoding="rgb8", is_bigendian=0,
                                                   step=3 * w_, data=np.ascontiguousarray(rgb, np.uint8).reshape(-1))))
            for topic, msg in msgs:
                w.write(conns[topic], stamp, store.serialize_cdr(msg, msg.__msgtype__))
    _replace(tmp, path)
    return path


def _pose(T, R: np.ndarray, t_mm: np.ndarray):
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    t = np.asarray(t_mm, dtype=np.float64) / 1000.0
    return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=t[0], y=t[1], z=t[2]),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))


def write_pose_bag(path: str | Path, lines: list[dict], obj_ids: list[int],
                   boxes: dict[int, tuple[np.ndarray, np.ndarray]]) -> Path:
    """Write the poses of ``lines`` (poses.jsonl's records) as a rosbag2 (MCAP) folder (see the module's
    docstring), replacing an existing one. obj_ids: an object topic each; boxes: obj_id -> (centre (3,),
    size (3,)) mm of its model's bounding box in the model frame. Returns: path."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    path = Path(path)
    store = pose_typestore()
    T = store.types
    tmp = _fresh(path)
    with Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        topics = {o: w.add_connection(POSES_TOPIC.format(o), "geometry_msgs/msg/PoseArray", typestore=store)
                  for o in obj_ids}
        detections = w.add_connection(DETECTIONS_TOPIC, "vision_msgs/msg/Detection3DArray", typestore=store)
        for line in sorted(lines, key=lambda x: (x["stamp"]["sec"], x["stamp"]["nanosec"], x["frame"])):
            stamp = line["stamp"]["sec"] * 10**9 + line["stamp"]["nanosec"]
            header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](**line["stamp"]),
                                              frame_id=line["frame_id"])
            dets, per_obj = [], {o: [] for o in obj_ids}
            for p in line["poses"]:
                R, t = np.reshape(p["cam_R_m2c"], (3, 3)), np.asarray(p["cam_t_m2c"], dtype=np.float64)
                per_obj[p["obj_id"]].append(_pose(T, R, t))
                centre, size = boxes[p["obj_id"]]
                hyp = T["vision_msgs/msg/ObjectHypothesisWithPose"](
                    hypothesis=T["vision_msgs/msg/ObjectHypothesis"](class_id=str(p["obj_id"]), score=float(p["score"])),
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(T, R, t), covariance=np.zeros(36)))
                box = T["vision_msgs/msg/BoundingBox3D"](
                    center=_pose(T, R, t + R @ centre),
                    size=T["geometry_msgs/msg/Vector3"](x=size[0] / 1000, y=size[1] / 1000, z=size[2] / 1000))
                dets.append(T["vision_msgs/msg/Detection3D"](header=header, results=[hyp], bbox=box, id=""))
            for o, poses in per_obj.items():
                msg = T["geometry_msgs/msg/PoseArray"](header=header, poses=poses)
                w.write(topics[o], stamp, store.serialize_cdr(msg, msg.__msgtype__))
            msg = T["vision_msgs/msg/Detection3DArray"](header=header, detections=dets)
            w.write(detections, stamp, store.serialize_cdr(msg, msg.__msgtype__))
    _replace(tmp, path)
    return path


# ------------------------------------------------------------------------------------------- estimation
def read_pose_log(path: str | Path) -> dict[int, dict]:
    """poses.jsonl -> frame index -> its record; {} when missing. A torn last line (a killed run) is cut
    off the file."""
    path = Path(path)
    if not path.exists():
        return {}
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
        atomic_write(path, lambda tmp: tmp.write_text(text))
    out = {}
    for n, line in enumerate(text.splitlines(), start=1):
        try:
            d = json.loads(line)
            out[int(d["frame"])] = d
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise BagError(f"{path}: line {n} is not a frame record of 'patchvote estimate-bag'; move the file away "
                           f"or choose another --out") from None
    return out


@dataclass(frozen=True)
class BagSummary:
    """frames: estimated in this run; done_before: found in poses.jsonl; unpaired: depth images without
    a colour image; poses: in this run; jsonl, bag: the outputs; rerun: the recording or None; seconds;
    failed: (frame, why) of the frames whose estimation raised, not recorded as done (a re-run tries
    them again)."""

    frames: int
    done_before: int
    unpaired: int
    poses: int
    jsonl: Path
    bag: Path
    rerun: Path | None
    seconds: float
    failed: list[tuple[int, str]] = field(default_factory=list)


def estimate_bag(bag: str | Path, topics: Topics, checkpoints: str | Path, objects: dict[int, int], masks_spec: str,
                 out_dir: str | Path, tolerance_s: float = 0.02, rerun: str | Path | None = None,
                 progress: bool = True) -> BagSummary:
    """Estimate the poses of ``objects`` (obj_id -> instances per frame) in every frame of a bag with
    3DPVNet (``checkpoints``) and the masks of ``masks_spec`` ('plane[:...]', 'none[:...]' or
    'maskrcnn:CKPT', which needs the colour topic), frame by frame as ``patchvote estimate-frame`` does, into OUT/poses.jsonl,
    then OUT/bag (see the module's docstring) and, when ``rerun`` is given, a Rerun recording of every
    frame (patchvote.rerun_log). Resumes a killed run. Raises BagError / ConfigError before writing."""
    from patchvote.estimate import PatchVoteEstimator
    from patchvote.runner import code_fingerprint, estimate_in_frame, input_content
    from patchvote.segment.sources import maskrcnn_options, open_mask_source

    start = time.perf_counter()
    if not (masks_spec in ("plane", "none") or masks_spec.startswith(("plane:", "none:", "maskrcnn:"))):
        raise ConfigError(f"--masks: expected 'plane', 'none' or 'maskrcnn:CHECKPOINT[,CHECKPOINT...]', "
                          f"got '{masks_spec}'")
    if masks_spec.startswith("maskrcnn:") and not topics.rgb:
        raise ConfigError("--masks maskrcnn segments the colour images: give --rgb-topic")
    if not objects:
        raise ConfigError("--objects: expected at least one object id, e.g. 1 or 1,5,6")
    if min(objects.values()) < 1:
        raise ConfigError(f"--instances: expected at least 1, got {min(objects.values())}")
    frames = BagFrames(bag, topics, tolerance_s)
    estimator = PatchVoteEstimator.load(checkpoints, sorted(objects))
    masks = open_mask_source(masks_spec, diameters=estimator.diameters)
    out = Path(out_dir)
    jsonl = out / "poses.jsonl"
    resolved = lambda p: str(Path(p).resolve()) if Path(p).exists() else str(p)  # noqa: E731
    recorded = masks_spec
    if masks_spec.startswith("maskrcnn:"):  # the segmenter's folders, absolute
        folders, options = maskrcnn_options(masks_spec)
        recorded = "maskrcnn:" + ",".join([*map(resolved, folders), *(f"{k}=0" for k, on in options.items() if not on)])
    run = {"bag": resolved(bag), "topics": [topics.depth, topics.camera_info, topics.rgb],
           "checkpoints": resolved(checkpoints), "objects": {str(o): n for o, n in sorted(objects.items())},
           "masks": recorded, "sync_tolerance_s": tolerance_s, "code": code_fingerprint(),
           **input_content(checkpoints, masks_spec)}
    done = _resume(jsonl, out / "run.json", run, {f.index for f in frames.frames})
    todo = [f for f in frames.frames if f.index not in done]
    n_poses = 0
    bar = tqdm(total=len(frames), initial=len(frames) - len(todo), desc="estimate-bag", unit="frame",
               disable=not progress)
    failed: list[tuple[int, str]] = []
    with open(jsonl, "a") as fh:
        for f in frames.read(skip=set(done)):
            t0 = time.perf_counter()
            frame = Frame(0, f.index, f.K, f.rgb, f.depth, ())
            try:
                found, skips, _ = estimate_in_frame(frame, masks, estimator, dict(objects))
            except PatchvoteError as e:  # e.g. a segment no depth in mm can give: the frame is not done
                failed.append((f.index, str(e)))
                bar.update(1)
                continue
            line = {"frame": f.index, "stamp": {"sec": f.stamp_ns // 10**9, "nanosec": f.stamp_ns % 10**9},
                    "frame_id": f.frame_id,
                    "poses": [{"obj_id": e.obj_id, "score": e.score, "cam_R_m2c": e.R.reshape(-1).tolist(),
                               "cam_t_m2c": e.t.tolist()} for e in found],
                    "skipped": [{"obj_id": s.obj_id, "reason": s.reason} for s in skips],
                    "seconds": time.perf_counter() - t0}
            fh.write(json.dumps(line) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
            done[f.index] = line
            n_poses += len(found)
            bar.update(1)
    bar.close()
    lines = [done[f.index] for f in frames.frames if f.index in done]
    boxes = {}
    for o, m in estimator.objects.items():
        lo, hi = m.mesh.vertices.min(axis=0), m.mesh.vertices.max(axis=0)
        boxes[o] = ((lo + hi) / 2, hi - lo)
    out_bag = write_pose_bag(out / "bag", lines, sorted(objects), boxes)
    recording = None
    if rerun is not None:
        from patchvote.rerun_log import SceneFrame, write_recording

        scenes = (SceneFrame(f.index, f.stamp_ns, f.K, f.depth, f.rgb,
                             [(p["obj_id"], p["score"], _T(p)) for p in done[f.index]["poses"]])
                  for f in frames.read(skip={f.index for f in frames.frames} - set(done)))
        recording = write_recording(rerun, scenes, {o: m.mesh for o, m in estimator.objects.items()}, estimator,
                                    progress=progress)
    return BagSummary(len(todo) - len(failed), len(frames) - len(todo), frames.unpaired, n_poses, jsonl, out_bag,
                      recording, time.perf_counter() - start, failed)


def _resume(jsonl: Path, run_file: Path, run: dict, frames: set[int]) -> dict[int, dict]:
    """The frames done (see read_pose_log), after checking that they were made as ``run`` says when
    ``frames`` are left to do; ``run`` is recorded in ``run_file`` while none is done."""
    done = read_pose_log(jsonl)
    if not done:
        save_json(run_file, run)
        return done
    try:
        before = json.loads(run_file.read_text()) if run_file.exists() else run
    except json.JSONDecodeError:
        raise BagError(f"{run_file}: not JSON; delete it and {jsonl.name} to start afresh") from None
    changed = [f"{k} {before.get(k)} -> {v}" for k, v in run.items() if before.get(k) != v]
    if changed and frames - set(done):
        raise ConfigError(f"{jsonl}: its {len(done)} frames done were estimated otherwise ({'; '.join(changed)}); "
                          f"resuming would mix two runs in one file: move it away or choose another --out")
    return done


def _T(pose: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.reshape(pose["cam_R_m2c"], (3, 3))
    T[:3, 3] = pose["cam_t_m2c"]
    return T
