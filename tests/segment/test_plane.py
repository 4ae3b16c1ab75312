"""The plane mask source: support plane, foreground and components on synthetic frames whose plane and
objects are known; a clear skip on frames without a plane; the runner's use of class-agnostic segments."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from patchvote.bop.dataset import Frame
from patchvote.errors import ConfigError
from patchvote.estimate import PoseEstimate, PoseEstimator
from patchvote.geometry.mesh import Mesh
from patchvote.geometry.rotations import axis_angle_to_matrix
from patchvote.geometry.se3 import make_T
from patchvote.runner import estimate_depth, estimate_in_frame
from patchvote.segment.plane import NoPlaneError, PlaneParams, segment_plane
from patchvote.segment.sources import PlaneMasks, open_mask_source
from patchvote.synth.noise import DepthNoise, apply_depth_noise
from patchvote.synth.objects import write_demo_models
from patchvote.synth.render import Renderer
from patchvote.synth.scenes import LM_CAMERA, SynthConfig, look_at, render_views

K = LM_CAMERA.K
W, H = LM_CAMERA.width, LM_CAMERA.height


@pytest.fixture(scope="module")
def demo_models(tmp_path_factory) -> Path:
    return write_demo_models(tmp_path_factory.mktemp("plane") / "models")


@pytest.fixture(scope="module")
def views(demo_models):
    """Four noisy views of demo parts 1-3 and one distractor on a table, 0.6-1 m away."""
    cfg = SynthConfig(scenes=4, images=1, objects=(1, 2, 3), distractors=1, distance_mm=(600.0, 1000.0),
                      elevation_deg=(45.0, 70.0), seed=3)
    out = []
    for v in render_views(demo_models, cfg):
        depth = apply_depth_noise(v.depth, v.normals, v.K, DepthNoise.preset("structured-light"),
                                  np.random.default_rng(v.scene_id))
        out.append((v, depth))
    return out


def _true_plane(T_w2c: np.ndarray) -> np.ndarray:
    """The table z = 0 in the camera frame: (n, c) with n . p + c = 0 and c > 0."""
    n = T_w2c[:3, :3] @ np.array([0.0, 0.0, 1.0])
    c = -n @ T_w2c[:3, 3]
    return np.r_[n, c] if c > 0 else -np.r_[n, c]


def test_plane_and_components_match_the_known_scene(views):
    d = 90.55  # demo part 2, the smallest
    ious = []
    for v, depth in views:
        seg = segment_plane(depth, v.K, d)
        true = _true_plane(v.T_w2c)
        angle = np.degrees(np.arccos(np.clip(seg.plane[:3] @ true[:3], -1, 1)))
        assert angle < 0.1 and abs(seg.plane[3] - true[3]) < 1.0, (angle, seg.plane[3], true[3])
        assert seg.plane_fraction > 0.5
        table = (v.visible == -1) & (depth > 0)
        # (a table pixel can take an object's depth by the sensor's lateral jitter: a few, at silhouettes)
        assert seg.support[table].mean() > 0.99 and seg.foreground[table].mean() < 1e-3
        # Every part is one component: one-to-one, by IoU. (A distractor box may lose a side wider than
        # 1.5 d as a wall; a part's own faces are narrower than d and never are.)
        bodies = [v.visible == i for i, pl in enumerate(v.placements) if pl.gt and (v.visible == i).sum() > 300]
        assert len(seg.components) >= len(bodies)
        for gt in bodies:
            assert not (seg.walls & gt).any()
            iou = [(c & gt).sum() / (c | gt).sum() for c in seg.components]
            ious.append(max(iou))
            # no component straddles two bodies
            j = int(np.argmax(iou))
            others = (v.visible >= 0) & ~gt
            assert (seg.components[j] & others).sum() < 0.02 * seg.components[j].sum()
    # Measured: 0.68-0.98, median 0.89 (the parts' lowest 0.06 d and their ragged silhouettes are lost)
    assert np.median(ious) > 0.85 and min(ious) > 0.6, ious


def test_ransac_finds_the_plane_the_same_in_every_process(tmp_path):
    """A plane among outliers: found within its tolerance, and bit for bit the same in two processes
    (the fit is seeded numpy, not a multi-threaded library's)."""
    import subprocess
    import sys

    from patchvote.segment.plane import ransac_plane

    rng = np.random.default_rng(4)
    tilt = axis_angle_to_matrix(np.array([0.4, -0.2, 0.1]))
    on = np.c_[rng.uniform(-500, 500, (6000, 2)), rng.normal(0, 1.0, 6000)] @ tilt.T + (10.0, -20.0, 900.0)
    points = np.r_[on, rng.uniform(-600, 600, (4000, 3)) + (0, 0, 900.0)]
    np.save(tmp_path / "p.npy", points)
    plane, count = ransac_plane(points, 4.0, 500, np.random.default_rng(0))
    assert np.abs(on @ plane[:3] + plane[3]).max() < 6.0 and count >= 0.98 * len(on)
    code = ("import numpy as np; from patchvote.segment.plane import ransac_plane; "
            f"p, n = ransac_plane(np.load({str(tmp_path / 'p.npy')!r}), 4.0, 500, np.random.default_rng(0)); "
            "print(p.tobytes().hex(), n)")
    runs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout for _ in range(2)}
    assert runs == {plane.tobytes().hex() + f" {count}\n"}


def test_touching_bodies_at_different_depths_separate():
    # Two boxes on a table, the front one overlapping the back one in the image, 60 mm apart in depth.
    box = trimesh.creation.box((80.0, 80.0, 80.0))
    table = trimesh.creation.box((2000.0, 2000.0, 10.0))
    mesh = lambda t: Mesh(np.array(t.vertices), np.array(t.faces), np.array(t.vertex_normals))
    r = Renderer({"box": mesh(box), "table": mesh(table)})
    a = np.deg2rad(60.0)  # camera 800 mm away, 60 deg above the table
    T_w2c = look_at(np.array([0.0, -800.0 * np.cos(a), 800.0 * np.sin(a)]), np.zeros(3))
    place = lambda x, y, z: T_w2c @ make_T(np.eye(3), [x, y, z])
    out = r.render(K, W, H, [("table", place(0, 0, -5)), ("box", place(20, 50, 40)), ("box", place(-20, -50, 40))])
    depth = apply_depth_noise(out.depth, out.normals, K, DepthNoise.preset("structured-light"), np.random.default_rng(0))
    front, back = out.visible == 2, out.visible == 1
    assert front.sum() > 2000 and back.sum() > 2000
    # They touch in the image: a pixel of one is next to a pixel of the other.
    assert (front[1:] & back[:-1]).any() or (front[:-1] & back[1:]).any()
    seg = segment_plane(depth, K, 138.6)  # d of the box
    assert len(seg.components) == 2
    for gt in (front, back):
        assert max((c & gt).sum() / (c | gt).sum() for c in seg.components) > 0.85


def _heap_of_balls() -> np.ndarray:
    """(H, W) depth mm of a heap of balls (radius 25-60 mm) filling the view at 0.5-0.9 m: no plane."""
    radii = (25.0, 35.0, 45.0, 60.0)
    spheres = {r: trimesh.creation.icosphere(3, r) for r in radii}
    r = Renderer({k: Mesh(np.array(m.vertices), np.array(m.faces), np.array(m.vertex_normals)) for k, m in spheres.items()})
    rng = np.random.default_rng(0)
    balls = []
    for _ in range(200):
        z = rng.uniform(500.0, 900.0)
        x, y = rng.uniform(-0.6, 0.6) * z, rng.uniform(-0.45, 0.45) * z
        balls.append((radii[rng.integers(len(radii))], make_T(np.eye(3), [x, y, z])))
    return r.render(K, W, H, balls).depth


def test_a_frame_without_a_plane_is_a_clear_skip():
    depth = _heap_of_balls()
    assert (depth > 0).mean() > 0.85
    with pytest.raises(NoPlaneError, match=r"no support plane: the dominant plane holds \d+ % of the valid points, "
                                           r"at least 10 % needed"):
        segment_plane(depth, K, 100.0)
    with pytest.raises(NoPlaneError, match="only 0 valid depth pixels"):
        segment_plane(np.zeros((H, W), np.float32), K, 100.0)
    # Through the runner: a skip with that reason for each object asked for, no pose, no exception.
    frame = Frame(0, 0, K, None, depth, ())
    found, skips, _ = estimate_in_frame(frame, PlaneMasks({1: 100.0, 2: 80.0}), _Stub(), {1: 1, 2: 3})
    assert found == [] and [s.obj_id for s in skips] == [1, 2]
    assert all(s.reason.startswith("no support plane: the dominant plane holds") for s in skips)


def test_a_plane_with_nothing_on_it_is_a_skip():
    slab = trimesh.creation.box((3000.0, 3000.0, 10.0))
    r = Renderer({"t": Mesh(np.array(slab.vertices), np.array(slab.faces), np.array(slab.vertex_normals))})
    out = r.render(K, W, H, [("t", make_T(np.eye(3), [0, 0, 905.0]))])
    frame = Frame(3, 7, K, None, out.depth, ())
    found, skips, _ = estimate_in_frame(frame, PlaneMasks({1: 100.0}), _Stub(), {1: 1})
    assert found == [] and len(skips) == 1
    assert skips[0].reason.startswith("scene 3 image 7: nothing stands on the support plane")


class _Stub(PoseEstimator):
    """Scores a segment by how much of it lies in the object's own image half (object 1: left, 2:
    right), one pose per segment whose translation is the segment's centroid."""

    method = "stub"
    min_points = 10

    def __init__(self):
        super().__init__({1: 138.6, 2: 138.6}, None)

    def pose_model(self, obj_id):
        raise AssertionError("no whole scene here: the places are not shared")

    def estimate_object(self, obj_id, cloud, max_instances, frame, whole_scene=False):
        left = float(np.mean(cloud[:, 0] < 0))
        score = left if obj_id == 1 else 1 - left
        return [PoseEstimate(obj_id, make_T(np.eye(3), cloud.mean(0)), score)]


def test_a_segment_goes_to_the_object_that_explains_it_best():
    # Two boxes standing on a table, one left and one right of the image centre.
    box = trimesh.creation.box((80.0, 80.0, 80.0))
    table = trimesh.creation.box((2000.0, 2000.0, 10.0))
    mesh = lambda t: Mesh(np.array(t.vertices), np.array(t.faces), np.array(t.vertex_normals))
    r = Renderer({"box": mesh(box), "table": mesh(table)})
    T = make_T(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 900.0])  # looking straight down at the table
    out = r.render(K, W, H, [("table", T @ make_T(np.eye(3), [0, 0, -5])), ("box", T @ make_T(np.eye(3), [-150, 0, 40])),
                             ("box", T @ make_T(np.eye(3), [150, 0, 40]))])
    frame = Frame(0, 0, K, None, out.depth, ())
    masks = PlaneMasks({1: 138.6, 2: 138.6}, whole=False)
    found, skips, _ = estimate_in_frame(frame, masks, _Stub(), {1: 1, 2: 1})
    assert sorted(e.obj_id for e in found) == [1, 2] and all(e.score > 0.99 for e in found)
    x = {e.obj_id: e.t[0] for e in found}
    assert x[1] < -100 and x[2] > 100  # object 1 got the left box, object 2 the right one
    # Each object alone: whole mode by default, the whole foreground is one segment per object.
    found, _ = estimate_depth(_Stub(), out.depth, K, {1: 2}, PlaneMasks({1: 138.6}))
    assert len(found) == 1 and abs(found[0].t[0]) < 10  # one pose for the whole foreground: its centroid


def test_params_parse_and_errors(demo_models):
    p = PlaneParams.parse("plane:cluster_tolerance=0.05,min_pixels=300")
    assert p.cluster_tolerance == 0.05 and p.min_pixels == 300 and isinstance(p.min_pixels, int)
    assert PlaneParams.parse(p.spec()) == p and PlaneParams().spec() == "plane"
    with pytest.raises(ConfigError, match="expected name=value with a name among"):
        PlaneParams.parse("plane:tolerance=0.05")
    with pytest.raises(ConfigError, match="min_height must be > 0"):
        PlaneParams.parse("plane:min_height=0")
    with pytest.raises(ConfigError, match="needs the objects' diameters"):
        open_mask_source("plane")
    src = open_mask_source("plane:whole=1,min_height=0.1", diameters={1: 50.0})
    assert isinstance(src, PlaneMasks) and src.whole is True and src.params.min_height == 0.1
    with pytest.raises(ConfigError, match=r"no diameter known for object\(s\) \[2\]"):
        src.masks(Frame(0, 0, K, None, np.zeros((H, W), np.float32), ()), {2})


def test_cli_estimate_frame_plane_without_a_plane_says_why(tmp_path, tiny_checkpoints, capsys):
    from patchvote.bop import io
    from patchvote.cli import main

    depth = _heap_of_balls()
    io.save_depth(tmp_path / "d.png", depth, 1.0)
    io.save_camera(tmp_path / "cam.json", io.Camera(K, W, H, 1.0))
    args = ["estimate-frame", "--depth", str(tmp_path / "d.png"), "--camera", str(tmp_path / "cam.json"),
            "--checkpoints", str(tiny_checkpoints), "--masks", "plane", "--obj", "1", "--out", str(tmp_path / "o.json")]
    assert main(args) == 0
    out = json.loads((tmp_path / "o.json").read_text())
    assert out["poses"] == [] and out["skipped"][0]["reason"].startswith("no support plane")
    assert main(args[:-4] + ["--out", str(tmp_path / "o.json")]) == 2  # --masks plane without --obj
    assert "--masks plane needs --obj" in capsys.readouterr().err


def test_cli_plane_options_and_instances_without_targets(demo_models, tmp_path):
    from patchvote.bop.dataset import BopDataset
    from patchvote.cli import _masks_spec, build_parser
    from patchvote.runner import image_targets
    from patchvote.segment.sources import WholeScene

    argv = ["estimate", "--dataset", "D", "--out", "o.csv", "--plane-cluster-tol", "0.05", "--plane-min-pixels", "300"]
    args = build_parser().parse_args(argv + ["--masks", "plane", "--plane-targets", "components", "--instances", "12"])
    spec = _masks_spec(args)
    assert spec == "plane:cluster_tolerance=0.05,min_pixels=300,whole=0"
    src = open_mask_source(spec, diameters={1: 90.0})
    assert src.whole is False and src.params == PlaneParams(cluster_tolerance=0.05, min_pixels=300)
    # The same options decide what the whole scene leaves out as the support plane.
    spec = _masks_spec(build_parser().parse_args(argv + ["--masks", "none"]))
    assert spec == "none:cluster_tolerance=0.05,min_pixels=300"
    src = open_mask_source(spec, diameters={1: 90.0})
    assert isinstance(src, WholeScene) and src.params == PlaneParams(cluster_tolerance=0.05, min_pixels=300)
    with pytest.raises(ConfigError, match="--plane-targets: an option of --masks plane"):
        _masks_spec(build_parser().parse_args(argv + ["--masks", "none", "--plane-targets", "whole"]))
    with pytest.raises(ConfigError, match="whole= is an option of plane masks, not of none"):
        open_mask_source("none:whole=1", diameters={1: 90.0})
    # --instances: every image of a dataset without targets or ground truth, that many of each object.
    from patchvote.synth.scenes import generate_dataset

    root = generate_dataset(demo_models, tmp_path / "ds", SynthConfig(scenes=2, images=2, objects=(1,), distractors=0))
    (root / "test_targets_bop19.json").unlink()
    targets = image_targets(BopDataset(root), instances=12, obj_ids=[1, 3])
    assert targets == {(s, i): {1: 12, 3: 12} for s in (0, 1) for i in (0, 1)}
    with pytest.raises(ConfigError, match="--instances: expected at least 1"):
        image_targets(BopDataset(root), instances=0)
