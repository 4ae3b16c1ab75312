"""ROS bags in, poses out: bags written here with rosbags itself from the depth of synthetic frames give,
in both depth encodings, the poses estimate-frame gives on the same frames; the output bag holds them;
bad topics, types, encodings and a missing camera_info are refused naming them, before anything is
written; a killed run resumes without a duplicate frame; the Rerun recording reads back."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from patchvote import cli
from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.rosbag import DETECTIONS_TOPIC, POSES_TOPIC, BagFrames, Topics, pose_typestore
from tests.tiny import train_again_in_place

DEPTH, INFO, RGB = "/camera/aligned_depth_to_color/image_raw", "/camera/aligned_depth_to_color/camera_info", \
    "/camera/color/image_raw"
FRAME_ID = "camera_color_optical_frame"
T0 = 1_700_000_000 * 10**9  # the first frame's stamp, ns
PERIOD = 100_000_000  # 10 Hz


@pytest.fixture(scope="module")
def frames(part_scenes):
    """Scene 0's frames: (depth (H, W) uint16 mm, K, rgb)."""
    ds = BopDataset(part_scenes)
    return [(np.round(f.depth).astype(np.uint16), f.K, f.rgb) for f in ds.frames(scene_ids=[0], load_masks=False)]


def write_bag(path: Path, frames, encoding: str = "16UC1", ros1: bool = False, rgb_shift_ns: int = 0,
              topics: dict | None = None, skip_info: bool = False, rgb_frame_id: str = FRAME_ID,
              plugin: str = "mcap", repeat: int = 1) -> Path:
    """A bag of ``frames`` written with rosbags: depth in ``encoding`` (16UC1 mm, 32FC1 m, or another),
    its camera_info (a topic without messages when ``skip_info``), rgb8 colour ``rgb_shift_ns`` after."""
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = store.types
    topics = topics or {"depth": (DEPTH, "sensor_msgs/msg/Image"), "info": (INFO, "sensor_msgs/msg/CameraInfo"),
                        "rgb": (RGB, "sensor_msgs/msg/Image")}
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if plugin == "mcap" else StoragePlugin.SQLITE3)
    with writer as w:
        conns = {k: w.add_connection(t, m, typestore=store) for k, (t, m) in topics.items()}
        for n, (depth, K, rgb) in enumerate(frames * repeat):
            stamp = T0 + n * PERIOD

            def header(ns, frame_id=FRAME_ID):
                time_ = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
                if ros1:
                    return T["std_msgs/msg/Header"](seq=n, stamp=time_, frame_id=frame_id)
                return T["std_msgs/msg/Header"](stamp=time_, frame_id=frame_id)

            h, w_ = depth.shape
            if encoding == "32FC1":
                data = (depth.astype(np.float32) / np.float32(1000.0)).astype("<f4")
                data[depth == 0] = np.nan
            elif encoding == "16UC1":
                data = depth.astype("<u2")
            else:
                data = (depth // 256).astype(np.uint8)
            img = T["sensor_msgs/msg/Image"](header=header(stamp), height=h, width=w_, encoding=encoding, is_bigendian=0,
                                             step=w_ * data.itemsize, data=data.view(np.uint8).reshape(-1))
            k = {"K" if ros1 else "k": K.reshape(-1), "D" if ros1 else "d": np.zeros(5),
                 "R" if ros1 else "r": np.eye(3).reshape(-1), "P" if ros1 else "p": np.hstack([K, np.zeros((3, 1))]).reshape(-1)}
            info = T["sensor_msgs/msg/CameraInfo"](
                header=header(stamp), height=h, width=w_, distortion_model="plumb_bob", **k, binning_x=0, binning_y=0,
                roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
            colour = T["sensor_msgs/msg/Image"](header=header(stamp + rgb_shift_ns, rgb_frame_id), height=rgb.shape[0],
                                                width=rgb.shape[1], encoding="rgb8", is_bigendian=0, step=rgb.shape[1] * 3,
                                                data=np.ascontiguousarray(rgb).reshape(-1))
            ser = (lambda m: store.serialize_ros1(m, m.__msgtype__)) if ros1 else (lambda m: store.serialize_cdr(m, m.__msgtype__))
            if "rgb" in conns:  # colour first, as a driver may publish it
                w.write(conns["rgb"], stamp + rgb_shift_ns, ser(colour))
            w.write(conns["depth"], stamp, ser(img))
            if "info" in conns and not skip_info:
                w.write(conns["info"], stamp, ser(info))
    return path


def run_cli(argv, capsys):
    code = cli.main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def bag_args(bag, out, ckpts, *extra):
    return ["estimate-bag", "--bag", str(bag), "--depth-topic", DEPTH, "--camera-info-topic", INFO, "--checkpoints",
            str(ckpts), "--objects", "1", "--instances", "2", "--out", str(out), "--quiet", *extra]


def read_lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


# ----------------------------------------------------------------------------------------------- reading
def test_frames_of_every_bag_kind_are_the_same(frames, tmp_path):
    """MCAP, sqlite3 and ROS 1 bags, 16UC1 and 32FC1: the same depth (mm), K, stamps and colour."""
    bags = {"mcap": write_bag(tmp_path / "a", frames, rgb_shift_ns=3_000_000),
            "sqlite3": write_bag(tmp_path / "b", frames, plugin="sqlite3"),
            "ros1": write_bag(tmp_path / "c.bag", frames, ros1=True),
            "32FC1": write_bag(tmp_path / "d", frames, "32FC1")}
    for kind, bag in bags.items():
        got = BagFrames(bag, Topics(DEPTH, INFO, RGB))
        assert len(got) == len(frames) and got.unpaired == 0, kind
        read = sorted(got.read(), key=lambda f: f.index)
        assert [f.index for f in read] == list(range(len(frames)))
        for f, (depth, K, rgb) in zip(read, frames):
            assert f.stamp_ns == T0 + f.index * PERIOD and f.frame_id == FRAME_ID
            assert f.depth.dtype == np.float32 and np.array_equal(f.K, K)
            tol = 1e-3 if kind == "32FC1" else 0.0
            np.testing.assert_allclose(f.depth, depth, atol=tol, rtol=0)
            assert np.array_equal(f.rgb, rgb), kind


def test_colour_is_paired_within_the_tolerance(frames, tmp_path):
    bag = write_bag(tmp_path / "late", frames, rgb_shift_ns=30_000_000)  # colour 30 ms after its depth
    assert len(BagFrames(bag, Topics(DEPTH, INFO, RGB), tolerance_s=0.04)) == len(frames)
    with pytest.raises(Exception, match=r"no depth image on .* has a colour image .* within 0.02 s"):
        BagFrames(bag, Topics(DEPTH, INFO, RGB), tolerance_s=0.02)


# ------------------------------------------------------------------------------------ poses, both encodings
@pytest.fixture(scope="module")
def frame_poses(frames, part_checkpoints, tmp_path_factory):
    """estimate-frame's poses of each frame (plane masks, two instances), from a depth PNG in mm."""
    folder = tmp_path_factory.mktemp("frames")
    poses = []
    for n, (depth, K, _) in enumerate(frames):
        io.save_depth(folder / f"{n}.png", depth, 1.0)
        io.save_camera(folder / "camera.json", io.Camera(K, depth.shape[1], depth.shape[0], 1.0))
        assert cli.main(["estimate-frame", "--depth", str(folder / f"{n}.png"), "--camera", str(folder / "camera.json"),
                         "--masks", "plane", "--obj", "1", "--instances", "2", "--checkpoints", str(part_checkpoints),
                         "--out", str(folder / f"{n}.json")]) == 0
        poses.append(json.loads((folder / f"{n}.json").read_text())["poses"])
    assert sum(len(p) for p in poses) >= len(frames)  # the part is found: the comparison below has poses to compare
    return poses


@pytest.mark.parametrize("encoding", ["16UC1", "32FC1"])
def test_bag_poses_equal_estimate_frames(encoding, frames, frame_poses, part_checkpoints, tmp_path, capsys):
    bag = write_bag(tmp_path / "in", frames, encoding)
    out = tmp_path / "out"
    extra = ["--rerun", str(tmp_path / "seen.rrd")] if encoding == "16UC1" else []
    code, stdout, err = run_cli(bag_args(bag, out, part_checkpoints, *extra), capsys)
    assert code == 0, err
    assert f"{len(frames)} frames (0 already done)" in stdout
    lines = read_lines(out / "poses.jsonl")
    assert sorted(x["frame"] for x in lines) == list(range(len(frames)))
    tol = dict(t=1e-6, R=1e-9) if encoding == "16UC1" else dict(t=0.05, R=1e-4)  # 32FC1: metres in float32
    for line in lines:
        n = line["frame"]
        assert line["stamp"] == {"sec": (T0 + n * PERIOD) // 10**9, "nanosec": (T0 + n * PERIOD) % 10**9}
        assert line["frame_id"] == FRAME_ID
        want = frame_poses[n]
        assert [p["obj_id"] for p in line["poses"]] == [p["obj_id"] for p in want]
        for got, exp in zip(line["poses"], want):
            assert abs(got["score"] - exp["score"]) < 1e-3
            np.testing.assert_allclose(got["cam_t_m2c"], exp["cam_t_m2c"], atol=tol["t"], rtol=0)
            np.testing.assert_allclose(got["cam_R_m2c"], exp["cam_R_m2c"], atol=tol["R"], rtol=0)
    check_pose_bag(out / "bag", lines)
    if extra:
        check_recording(tmp_path / "seen.rrd", lines)


def check_pose_bag(bag: Path, lines: list[dict]) -> None:
    """The output bag holds each frame's poses, in metres and quaternions, as PoseArray and Detection3DArray."""
    from scipy.spatial.transform import Rotation

    by_stamp = {x["stamp"]["sec"] * 10**9 + x["stamp"]["nanosec"]: x for x in lines}
    seen = {POSES_TOPIC.format(1): 0, DETECTIONS_TOPIC: 0}
    with AnyReader([bag], default_typestore=pose_typestore()) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {
            POSES_TOPIC.format(1): "geometry_msgs/msg/PoseArray", DETECTIONS_TOPIC: "vision_msgs/msg/Detection3DArray"}
        for c, stamp, raw in reader.messages():
            msg = reader.deserialize(raw, c.msgtype)
            line = by_stamp[stamp]
            assert msg.header.frame_id == FRAME_ID
            assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamp
            seen[c.topic] += 1
            if c.topic == DETECTIONS_TOPIC:
                assert [d.results[0].hypothesis.class_id for d in msg.detections] == [str(p["obj_id"]) for p in line["poses"]]
                assert [d.results[0].hypothesis.score for d in msg.detections] == [p["score"] for p in line["poses"]]
                poses = [d.results[0].pose.pose for d in msg.detections]
            else:
                poses = msg.poses
            assert len(poses) == len(line["poses"])
            for pose, p in zip(poses, line["poses"]):
                t = np.array([pose.position.x, pose.position.y, pose.position.z]) * 1000
                np.testing.assert_allclose(t, p["cam_t_m2c"], atol=1e-9)
                q = pose.orientation
                R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
                np.testing.assert_allclose(R.reshape(-1), p["cam_R_m2c"], atol=1e-9)
    assert seen == {POSES_TOPIC.format(1): len(lines), DETECTIONS_TOPIC: len(lines)}


def check_recording(rrd: Path, lines: list[dict]) -> None:
    """Rerun's own reader finds the scene, the camera, the overlay, each pose's model, votes and clusters,
    on the frame timeline, the poses at the translations of poses.jsonl."""
    from rerun.chunk import RrdReader

    chunks = RrdReader(rrd).stream().to_chunks()
    entities = {c.entity_path for c in chunks}
    assert {"/world/scene", "/world/camera", "/overlay"} <= entities
    n_poses = max(len(x["poses"]) for x in lines)
    for n in range(n_poses):
        for kind in ("estimates", "votes", "clusters"):
            assert f"/world/{kind}/{n}_obj_000001" in entities, (kind, sorted(entities))
        assert f"/world/estimates/{n}_obj_000001/mesh" in entities
    scene_rows = sum(c.num_rows for c in chunks if c.entity_path == "/world/scene")
    assert scene_rows == len(lines)
    translations = []
    for c in chunks:
        if c.entity_path == "/world/estimates/0_obj_000001":
            batch = c.to_record_batch()
            frames_ = batch.column("frame").to_pylist()
            ts = batch.column(next(n for n in batch.schema.names if n.endswith("Transform3D:translation"))).to_pylist()
            translations += [(f, t[0]) for f, t in zip(frames_, ts)]
    want = {x["frame"]: x["poses"][0]["cam_t_m2c"] for x in lines if x["poses"]}
    assert {f for f, _ in translations} == set(want)
    for f, t in translations:
        np.testing.assert_allclose(t, want[f], atol=1e-3)


# ---------------------------------------------------------------------------------------------- refusals
@pytest.fixture(scope="module")
def good_bag(frames, tmp_path_factory):
    return write_bag(tmp_path_factory.mktemp("good") / "bag", frames[:1])


@pytest.mark.parametrize("case, argv, message", [
    ("depth topic", ["--depth-topic", "/camera/depth/nope"], r"no topic /camera/depth/nope \(--depth-topic\); the bag has: "
                                                             r"/camera/aligned_depth_to_color/camera_info"),
    ("info type", ["--camera-info-topic", DEPTH], r"topic /camera/aligned_depth_to_color/image_raw \(--camera-info-topic\) "
                                                  r"holds sensor_msgs/msg/Image messages, expected sensor_msgs/msg/CameraInfo"),
    ("colour as depth", ["--depth-topic", RGB], r"topic /camera/color/image_raw: message 0: field 'encoding' is 'rgb8': "
                                                r"expected a depth image, 16UC1 \(mm\) or 32FC1 \(m\)"),
    ("masks json", ["--masks", "segm.json"], r"--masks: expected 'plane', 'none' or 'maskrcnn:CHECKPOINT\[,CHECKPOINT\.\.\.\]', got 'segm.json'"),
    ("maskrcnn without colour", ["--masks", "maskrcnn:whatever"], r"--masks maskrcnn segments the colour images: give --rgb-topic"),
])
def test_bad_arguments_are_refused_and_nothing_is_written(case, argv, message, good_bag, tiny_checkpoints, tmp_path, capsys):
    out = tmp_path / "out"
    code, _, err = run_cli(bag_args(good_bag, out, tiny_checkpoints) + argv, capsys)
    assert code == 2 and "Traceback" not in err
    assert __import__("re").search(message, err), err
    assert not out.exists()


@pytest.mark.parametrize("case, kwargs, message", [
    ("8-bit depth", dict(encoding="mono8"), r"image_raw: message 0: field 'encoding' is 'mono8': expected a depth image"),
    ("camera_info without messages", dict(skip_info=True),
     r"topic /camera/aligned_depth_to_color/camera_info \(--camera-info-topic\) has no message"),
    ("no camera_info topic", dict(topics={"depth": (DEPTH, "sensor_msgs/msg/Image"), "rgb": (RGB, "sensor_msgs/msg/Image")}),
     r"no topic /camera/aligned_depth_to_color/camera_info \(--camera-info-topic\)"),
    ("unregistered", dict(rgb_frame_id="camera_depth_optical_frame"),
     r"the depth is not registered to the colour image on /camera/color/image_raw: depth 640x480 in frame "
     r"'camera_color_optical_frame', colour 640x480 in frame 'camera_depth_optical_frame'"),
])
def test_bad_bags_are_refused_and_nothing_is_written(case, kwargs, message, frames, tiny_checkpoints, tmp_path, capsys):
    bag = write_bag(tmp_path / "bag", frames[:1], **kwargs)
    out = tmp_path / "out"
    code, _, err = run_cli(bag_args(bag, out, tiny_checkpoints, "--rgb-topic", RGB), capsys)
    assert code == 2 and "Traceback" not in err
    assert __import__("re").search(message, err), err
    assert not out.exists()


def test_a_missing_bag_is_refused(tiny_checkpoints, tmp_path, capsys):
    code, _, err = run_cli(bag_args(tmp_path / "nope", tmp_path / "out", tiny_checkpoints), capsys)
    assert code == 2 and "nope: bag not found" in err and not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------------------------- resuming
def test_a_killed_run_resumes_without_duplicate_frames(frames, tiny_checkpoints, tmp_path, capsys):
    bag = write_bag(tmp_path / "bag", frames, repeat=2)
    n = 2 * len(frames)
    out = tmp_path / "out"
    argv = bag_args(bag, out, tiny_checkpoints)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "patchvote", *argv], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    jsonl = out / "poses.jsonl"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if jsonl.exists() and len(jsonl.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read().decode()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = read_lines(jsonl)
    assert 2 <= len(done) < n and not (out / "bag").exists()
    with open(jsonl, "a") as fh:  # a line torn by the kill
        fh.write('{"frame": %d, "stamp": ' % n)
    code, stdout, err = run_cli(argv, capsys)
    assert code == 0, err
    assert f"{n} frames ({len(done)} already done)" in stdout
    lines = read_lines(jsonl)
    assert sorted(x["frame"] for x in lines) == list(range(n))  # each frame once
    assert lines[: len(done)] == done  # the frames of the killed run kept as they were
    check_pose_bag(out / "bag", lines)
    # a re-run of the complete run estimates nothing; a run made otherwise is refused
    code, stdout, _ = run_cli(argv, capsys)
    assert code == 0 and f"{n} frames ({n} already done)" in stdout and read_lines(jsonl) == lines
    (out / "poses.jsonl").write_text("\n".join(json.dumps(x) for x in lines[:2]) + "\n")
    code, _, err = run_cli(argv + ["--instances", "1"], capsys)
    assert code == 2 and "were estimated otherwise (objects {'1': 2} -> {'1': 1})" in err


def test_a_network_trained_again_in_its_folder_is_not_resumed(frames, tiny_checkpoints, tmp_path, capsys):
    ckpts = tmp_path / "ckpts"
    shutil.copytree(tiny_checkpoints, ckpts)
    out = tmp_path / "out"
    argv = bag_args(write_bag(tmp_path / "bag", frames), out, ckpts)
    assert run_cli(argv, capsys)[0] == 0
    before = json.loads((out / "run.json").read_text())["source_content"]
    jsonl = out / "poses.jsonl"
    jsonl.write_text(jsonl.read_text().splitlines(keepends=True)[0])  # frames left to do
    train_again_in_place(ckpts)  # the same folder, other weights
    code, _, err = run_cli(argv, capsys)
    assert code == 2 and f"were estimated otherwise (source_content {before} -> " in err


def test_maskrcnn_masks_segment_the_colour_images(frames, part_scenes, tiny_checkpoints, tmp_path, capsys):
    """A Mask R-CNN (trained for two steps here) gets each frame's colour image from the bag: no frame
    is skipped for want of one, as a frame without colour would be. Its masks are poor: a frame whose
    mask no depth in mm can give is reported and left out of poses.jsonl, to be tried again."""
    from patchvote.bop.dataset import Frame
    from patchvote.segment.sources import open_mask_source

    seg = tmp_path / "maskrcnn"
    assert cli.main(["segment", "train", "--dataset", str(part_scenes), "--out", str(seg), "--backbone", "mobilenet",
                     "--epochs", "1", "--batch", "2", "--min-size", "120", "--max-size", "160", "--scenes", "1"]) == 0
    bag = write_bag(tmp_path / "bag", frames)
    code, _, err = run_cli(bag_args(bag, tmp_path / "out", tiny_checkpoints, "--rgb-topic", RGB, "--masks",
                                    f"maskrcnn:{seg}"), capsys)
    lines = read_lines(tmp_path / "out" / "poses.jsonl")
    failed = [int(x) for x in __import__("re").findall(r"^  frame (\d+): ", err, __import__("re").M)]
    assert code == (1 if failed else 0), err
    assert sorted([x["frame"] for x in lines] + failed) == list(range(len(frames)))
    assert "no rgb image" not in err + json.dumps(lines)
    source = open_mask_source(f"maskrcnn:{seg}")
    with pytest.raises(Exception, match="no rgb image for Mask R-CNN"):  # what a frame without colour gets
        source.masks(Frame(0, 0, frames[0][1], None, frames[0][0].astype(np.float32), ()), [1])
    # estimate-frame on the same depth and colour images finds the same poses, or skips the frame
    done = {x["frame"]: x["poses"] for x in lines}
    for n, (depth, K, rgb) in enumerate(frames):
        io.save_depth(tmp_path / "depth.png", depth, 1.0)
        io.save_rgb(tmp_path / "rgb.png", rgb)
        io.save_camera(tmp_path / "camera.json", io.Camera(K, depth.shape[1], depth.shape[0], 1.0))
        code, stdout, err = run_cli(["estimate-frame", "--depth", str(tmp_path / "depth.png"), "--rgb", str(tmp_path / "rgb.png"),
                                     "--camera", str(tmp_path / "camera.json"), "--masks", f"maskrcnn:{seg}", "--obj", "1",
                                     "--instances", "2", "--checkpoints", str(tiny_checkpoints)], capsys)
        assert code == 0, err
        got = json.loads(stdout)
        if n in done:
            assert [p["obj_id"] for p in got["poses"]] == [p["obj_id"] for p in done[n]]
            for a, b in zip(got["poses"], done[n]):
                np.testing.assert_allclose(a["cam_t_m2c"], b["cam_t_m2c"], atol=1e-6, rtol=0)
        else:
            assert not got["poses"] and got["skipped"], got
