import json

import numpy as np
import pytest

from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.errors import BopFormatError
from patchvote.synth.objects import write_model


def test_lmo_json_round_trip(lmo_dir, tmp_path):
    scene = lmo_dir / "test" / "000002"
    pairs = [
        (io.load_camera, io.save_camera, lmo_dir / "camera.json"),
        (io.load_models_info, io.save_models_info, lmo_dir / "models" / "models_info.json"),
        (io.load_scene_camera, io.save_scene_camera, scene / "scene_camera.json"),
        (io.load_scene_gt, io.save_scene_gt, scene / "scene_gt.json"),
        (io.load_scene_gt_info, io.save_scene_gt_info, scene / "scene_gt_info.json"),
        (io.load_test_targets, io.save_test_targets, lmo_dir / "test_targets_bop19.json"),
    ]
    for load, save, path in pairs:
        first = load(path)
        save(tmp_path / path.name, first)
        second = load(tmp_path / path.name)
        assert _equal(first, second), path.name


def test_lmo_content(lmo_dir):
    infos = io.load_models_info(lmo_dir / "models" / "models_info.json")
    assert sorted(infos) == [1, 5, 6, 8, 9, 10, 11, 12]
    assert infos[10].symmetric and infos[11].symmetric and not infos[1].symmetric  # eggbox, glue
    assert 100 < infos[6].diameter < 200
    gts = io.load_scene_gt(lmo_dir / "test" / "000002" / "scene_gt.json")
    assert len(gts) == 200 and all(np.allclose(g.R @ g.R.T, np.eye(3), atol=1e-2) for g in gts[3])


def test_lmo_model_round_trip(lmo_dir, tmp_path):
    m = io.load_model(lmo_dir / "models" / "obj_000001.ply")
    assert m.vertex_colors is not None and len(m.faces) > 1000
    write_model(tmp_path / "obj_000001.ply", m)
    m2 = io.load_model(tmp_path / "obj_000001.ply")
    assert np.allclose(m.vertices, m2.vertices, atol=1e-4)
    assert np.array_equal(m.faces, m2.faces)
    assert np.allclose(m.vertex_normals, m2.vertex_normals, atol=1e-5)
    assert np.allclose(m.vertex_colors, m2.vertex_colors, atol=1 / 255)


def test_lmo_dataset_frames(lmo_dir):
    ds = BopDataset(lmo_dir)
    frame = next(ds.frames(load_rgb=False))
    assert frame.scene_id == 2 and frame.depth is None and len(frame.instances) > 0
    assert frame.K.shape == (3, 3) and frame.instances[0].info is not None


def _equal(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(_equal(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.allclose(a, b, rtol=1e-12, atol=1e-12)
    return a == b


# ------------------------------------------------------------------------------------ malformed
def test_missing_file(tmp_path):
    with pytest.raises(BopFormatError, match=r"scene_gt\.json.*not found"):
        io.load_scene_gt(tmp_path / "scene_gt.json")


def test_wrong_json_type(tmp_path):
    p = tmp_path / "scene_gt.json"
    p.write_text(json.dumps([1, 2]))
    with pytest.raises(BopFormatError, match=r"scene_gt\.json: expected a JSON object"):
        io.load_scene_gt(p)
    p.write_text(json.dumps({"0": [{"cam_R_m2c": "eye", "cam_t_m2c": [0, 0, 1], "obj_id": 1}]}))
    with pytest.raises(BopFormatError, match=r"scene_gt\.json: field '0\[0\]\.cam_R_m2c'"):
        io.load_scene_gt(p)
    p = tmp_path / "models_info.json"
    p.write_text(json.dumps({"1": {"diameter": "big"}}))
    with pytest.raises(BopFormatError, match=r"models_info\.json: field '1\.diameter': expected a finite number"):
        io.load_models_info(p)


def test_non_finite_K(tmp_path):
    p = tmp_path / "scene_camera.json"
    p.write_text('{"0": {"cam_K": [NaN, 0, 320, 0, 570, 240, 0, 0, 1], "depth_scale": 1.0}}')
    with pytest.raises(BopFormatError, match=r"scene_camera\.json: field '0\.cam_K': contains non-finite"):
        io.load_scene_camera(p)
    p = tmp_path / "camera.json"
    p.write_text('{"fx": Infinity, "fy": 570, "cx": 320, "cy": 240, "width": 640, "height": 480}')
    with pytest.raises(BopFormatError, match=r"camera\.json: field 'fx': expected a finite number"):
        io.load_camera(p)


def test_depth_wrong_shape_or_dtype(tmp_path):
    import cv2

    p = tmp_path / "000000.png"
    cv2.imwrite(str(p), np.zeros((48, 64), np.uint8))
    with pytest.raises(BopFormatError, match=r"000000\.png: expected a single-channel 16-bit depth PNG, got uint8"):
        io.load_depth(p, 1.0)
    cv2.imwrite(str(p), np.zeros((48, 64), np.uint16))
    with pytest.raises(BopFormatError, match=r"000000\.png: expected a depth image of shape \(480, 640\), got \(48, 64\)"):
        io.load_depth(p, 1.0, (480, 640))
    cv2.imwrite(str(p), np.zeros((48, 64, 3), np.uint16))
    with pytest.raises(BopFormatError, match="single-channel"):
        io.load_depth(p, 1.0)


def test_depth_round_trip_and_range(tmp_path):
    d = np.array([[0.0, 400.04, 1500.06], [6553.5, np.nan, 1.25]], np.float32)
    io.save_depth(tmp_path / "d.png", d, 0.1)
    back = io.load_depth(tmp_path / "d.png", 0.1)
    assert np.allclose(back, np.nan_to_num(d), atol=0.05)
    with pytest.raises(BopFormatError, match="does not fit uint16"):
        io.save_depth(tmp_path / "e.png", np.full((2, 2), 7000.0), 0.1)
    assert not (tmp_path / "e.png").exists()


def test_empty_mesh(tmp_path):
    p = tmp_path / "obj_000001.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
                 "element face 0\nproperty list uchar int vertex_indices\nend_header\n")
    with pytest.raises(BopFormatError, match=r"obj_000001\.ply: mesh has no vertices"):
        io.load_model(p)
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                 "element face 0\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(BopFormatError, match=r"obj_000001\.ply: mesh has no faces"):
        io.load_model(p)
    with pytest.raises(BopFormatError, match=r"obj_000002\.ply: mesh file not found"):
        io.load_model(tmp_path / "obj_000002.ply")


def test_atomic_write_gives_the_usual_permissions(tmp_path):
    import os

    umask = os.umask(0o022)
    os.umask(umask)
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    io.atomic_write(tmp_path / "atomic.txt", lambda tmp: tmp.write_text("x"))
    assert (tmp_path / "atomic.txt").stat().st_mode & 0o777 == plain.stat().st_mode & 0o777
