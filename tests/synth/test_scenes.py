import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from patchvote import cli
from patchvote.bop import io
from patchvote.bop.dataset import BopDataset
from patchvote.errors import ConfigError
from patchvote.geometry.camera import pixel_rays
from patchvote.geometry.se3 import transform_points
from patchvote.synth import scenes
from patchvote.synth.noise import DepthNoise
from patchvote.synth.objects import write_demo_models
from patchvote.synth.render import Renderer
from patchvote.synth.scenes import SynthConfig, generate_dataset, visib_mask

SMALL = io.Camera(np.array([[286.2, 0, 162.6], [0, 286.8, 121.0], [0, 0, 1.0]]), 320, 240)  # LM at half size


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    return write_demo_models(tmp_path_factory.mktemp("models") / "models")


@pytest.fixture(scope="module")
def small_camera(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("cam") / "camera.json"
    io.save_camera(path, SMALL)
    return str(path)


@pytest.fixture(scope="module")
def exact(models, small_camera, tmp_path_factory) -> Path:
    cfg = SynthConfig(scenes=1, images=3, instances=2, distractors=4, noise="none", camera=small_camera,
                      distance_mm=(450.0, 900.0), seed=3)
    return generate_dataset(models, tmp_path_factory.mktemp("exact") / "ds", cfg)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_is_a_complete_bop_dataset(exact):
    names = set(_files(exact))
    assert {"camera.json", "test_targets_bop19.json", "models/models_info.json", "models/obj_000001.ply",
            "test/000000/scene_camera.json", "test/000000/scene_gt.json", "test/000000/scene_gt_info.json",
            "test/000000/rgb/000000.png", "test/000000/depth/000002.png"} <= names
    assert not any(Path(n).name.startswith(".") for n in names)
    cam = io.load_camera(exact / "camera.json")
    assert cam.depth_scale == 0.1 and (cam.width, cam.height) == (320, 240)
    ds = BopDataset(exact)
    targets = ds.test_targets()
    assert targets and all(t["scene_id"] == 0 for t in targets)
    for frame in ds.frames():
        assert frame.rgb.shape == (240, 320, 3) and frame.depth.shape == (240, 320)
        assert len(frame.instances) >= 4  # most of the 8 instances are in view
        assert sum(t["inst_count"] for t in targets if t["im_id"] == frame.im_id) == sum(
            i.info.visib_fract >= 0.1 for i in frame.instances)


def test_exact_depth_and_masks_match_a_re_rendering(exact, models):
    ds = BopDataset(exact)
    renderer = Renderer({o: ds.model(o) for o in ds.models_info})
    cams = ds.scene_camera(0)
    occluded = 0
    for frame in ds.frames():
        for inst in frame.instances:
            alone = renderer.render(frame.K, 320, 240, [(inst.obj_id, inst.T_m2c)])
            visible = inst.mask_visib
            assert np.array_equal(inst.mask, alone.depth > 0)
            # bop_toolkit's bop19 rule on distances along the ray, recomputed over the whole image.
            u, v = np.meshgrid(np.arange(320), np.arange(240))
            norm = np.sqrt(((u - frame.K[0, 2]) / frame.K[0, 0]) ** 2 + ((v - frame.K[1, 2]) / frame.K[1, 1]) ** 2 + 1)
            d_test, d_gt = frame.depth * norm, alone.depth * norm
            expected = (d_gt > 0) & ((d_gt - d_test <= 15.0) | (d_test == 0))
            assert (visible != expected).sum() <= 2  # float32 vs float64 at the 15 mm boundary
            assert np.array_equal(visible, visib_mask(frame.depth, alone.depth, frame.K))
            if visible.sum() > 20:
                dz = np.abs(frame.depth[visible] - alone.depth[visible])
                assert np.median(dz) < 0.5, (frame.im_id, inst.gt_id)
            info = inst.info
            assert info.px_count_visib == visible.sum() and info.px_count_valid <= info.px_count_all
            assert info.px_count_all >= inst.mask.sum()
            occluded += info.visib_fract < 0.95
            # The instance rests on the table: its lowest point is on z = 0 of the world frame.
            T_w2c = np.eye(4)
            T_w2c[:3, :3], T_w2c[:3, 3] = cams[frame.im_id].R_w2c, cams[frame.im_id].t_w2c
            pts_w = transform_points(np.linalg.inv(T_w2c) @ inst.T_m2c, ds.model(inst.obj_id).vertices)
            assert abs(pts_w[:, 2].min()) < 1e-6
    assert occluded > 0  # distractors and clutter do occlude


def test_gt_info_counts_the_truncated_part():
    mask = np.zeros((4, 6), bool)
    mask[1:3, 4:6] = True
    full = np.zeros((12, 18), bool)
    full[5:7, 10:14] = True  # the image starts at (6, 4) in the larger canvas
    depth = np.where(mask, 500.0, 0.0)
    depth[1, 4] = 0
    info = scenes.gt_info(mask, mask, depth, full, (6, 4))
    assert info.px_count_all == 8 and info.px_count_valid == 3 and info.px_count_visib == 4
    assert info.bbox_obj == (4, 1, 3, 1) and info.bbox_visib == (4, 1, 1, 1) and info.visib_fract == 0.5


def _layout(models, packing=None, upright=0.0):
    bodies = {o: scenes.RestingBody(io.load_model(models / f"obj_{o:06d}.ply")) for o in (1, 2, 3, 4)}
    distractors = {("d", i): scenes.RestingBody(m) for i, m in enumerate(scenes.distractor_shapes(np.random.default_rng(0)).values())}
    return scenes.random_layout(bodies, [1, 2, 3, 4], 3, distractors, 5, np.random.default_rng(1), packing, upright)


@pytest.mark.parametrize("packing, upright", [(None, 0.0), (0.6, 1.0)])
def test_placements_rest_on_the_table_without_overlap(models, packing, upright):
    placed = _layout(models, packing, upright)
    assert len(placed) == 17 and [p.gt for p in placed] == [True] * 12 + [False] * 5
    if upright == 1.0:  # standing as the model frame has them: turned about the vertical only
        assert all(np.isclose(p.T_m2w[2, 2], 1.0) for p in placed if p.gt)
    discs = []
    for p in placed:
        mesh_pts = transform_points(p.T_m2w, body_vertices(p.key, models))
        assert abs(mesh_pts[:, 2].min()) < 1e-6
        c = p.T_m2w[:2, 3]
        discs.append((c, np.linalg.norm(mesh_pts[:, :2] - c, axis=1).max()))
    for i in range(len(discs)):
        for j in range(i):
            assert np.linalg.norm(discs[i][0] - discs[j][0]) >= discs[i][1] + discs[j][1]


def test_packing_crowds_the_objects_and_leaves_the_distractors_around_them(models):
    def spread(placed):
        c = np.array([p.T_m2w[:2, 3] for p in placed if p.gt])
        return np.linalg.norm(c - c.mean(0), axis=1).mean(), c.mean(0)

    loose, _ = spread(_layout(models))
    packed = _layout(models, packing=0.6)
    tight, centre = spread(packed)
    assert tight < 0.8 * loose
    objects = max(np.linalg.norm(p.T_m2w[:2, 3] - centre) for p in packed if p.gt)
    assert all(np.linalg.norm(p.T_m2w[:2, 3] - centre) > 0.5 * objects for p in packed if not p.gt)


def body_vertices(key, models):
    if isinstance(key, int):
        return io.load_model(models / f"obj_{key:06d}.ply").vertices
    return list(scenes.distractor_shapes(np.random.default_rng(0)).values())[key[1]].vertices


def test_deterministic_and_scene_k_independent_of_the_count(models, small_camera, tmp_path):
    cfg = SynthConfig(scenes=1, images=2, distractors=2, camera=small_camera, seed=11)
    a = _files(generate_dataset(models, tmp_path / "a", cfg))
    b = _files(generate_dataset(models, tmp_path / "b", cfg))
    assert a == b
    c = _files(generate_dataset(models, tmp_path / "c", SynthConfig(scenes=2, images=2, distractors=2, camera=small_camera, seed=11)))
    assert {k: v for k, v in c.items() if k.startswith("test/000000/")} == {k: v for k, v in a.items() if k.startswith("test/000000/")}
    assert any(k.startswith("test/000001/") for k in c)
    d = _files(generate_dataset(models, tmp_path / "d", SynthConfig(scenes=1, images=2, distractors=2, camera=small_camera, seed=12)))
    assert d["test/000000/depth/000000.png"] != a["test/000000/depth/000000.png"]


def test_randomised_appearance_changes_colours_only(models, small_camera, tmp_path):
    cfg = SynthConfig(scenes=1, images=1, instances=2, distractors=0, noise="none", camera=small_camera, seed=5)
    plain = BopDataset(generate_dataset(models, tmp_path / "plain", cfg))
    varied = BopDataset(generate_dataset(models, tmp_path / "varied", SynthConfig(**{**cfg.__dict__, "randomise_appearance": True})))
    a, b = next(plain.frames()), next(varied.frames())
    np.testing.assert_array_equal(a.depth, b.depth)  # the same layout, camera and geometry
    masks = [i.mask_visib for i in a.instances]
    assert len(masks) == len(b.instances) > 2 and all(np.array_equal(m, i.mask_visib) for m, i in zip(masks, b.instances))
    # each instance's mean colour moved, by its own cast: two copies of one part no longer look alike
    shift = [b.rgb[m].mean(0) / np.maximum(a.rgb[m].mean(0), 1) for m in masks if m.sum() > 50]
    assert len(shift) >= 2 and all(np.abs(s - 1).max() > 0.03 for s in shift)
    assert np.abs(shift[0] - shift[1]).max() > 0.03


def _laplacian_variance(rgb: np.ndarray, where: np.ndarray) -> float:
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F)[where].var())


def test_desk_clutter_changes_the_look_not_the_objects(models, small_camera, tmp_path):
    cfg = SynthConfig(scenes=1, images=1, instances=2, distractors=0, noise="none", camera=small_camera, seed=5)
    plain = BopDataset(generate_dataset(models, tmp_path / "plain", cfg))
    desk = BopDataset(generate_dataset(models, tmp_path / "desk", SynthConfig(**{**cfg.__dict__, "clutter": "desk"})))
    a, b = next(plain.frames()), next(desk.frames())
    np.testing.assert_array_equal(a.depth, b.depth)
    assert len(a.instances) == len(b.instances) > 2
    assert all(np.array_equal(i.mask_visib, j.mask_visib) for i, j in zip(a.instances, b.instances))
    # the room behind the table is as busy as a real one: sharp edges everywhere, not soft colour fields
    room = a.depth == 0
    assert room.mean() > 0.05 and _laplacian_variance(b.rgb, room) > 5 * _laplacian_variance(a.rgb, room)


def test_lighting_changes_the_look_not_the_objects(models, small_camera, tmp_path):
    cfg = SynthConfig(scenes=1, images=1, instances=2, distractors=3, noise="none", camera=small_camera, seed=4)
    lambert = next(BopDataset(generate_dataset(models, tmp_path / "lambert", cfg)).frames())
    lamp = next(BopDataset(generate_dataset(models, tmp_path / "lamp", SynthConfig(**{**cfg.__dict__, "lighting": "shadows"}))).frames())
    np.testing.assert_array_equal(lambert.depth, lamp.depth)
    assert all(np.array_equal(i.mask_visib, j.mask_visib) for i, j in zip(lambert.instances, lamp.instances))
    assert np.abs(lambert.rgb.astype(int) - lamp.rgb).mean() > 3


def test_the_lamps_shadows_are_those_of_exact_shadow_rays(models, small_camera):
    """The shadow map against rays cast from every table pixel to the lamp through the placed meshes."""
    cfg = SynthConfig(distractors=6, noise="none", camera=small_camera, seed=1, lighting="shadows")
    gen = scenes._Generator(Path(models), cfg)
    _, T_w2c, placements, rng = next(gen._views(0))
    half, texture, _ = gen.scene_look(0)
    r, depth, table = gen._surfaces(T_w2c, placements, (half, texture))
    lamp_w = np.array([700.0, 400.0, 1100.0])
    _, lit, _ = gen.lamp(T_w2c, placements, lamp_w, depth, r.normals, np.where(table, -1, r.visible), 0.0, rng)

    world = o3d.t.geometry.RaycastingScene()
    for p in placements:
        world.add_triangles(o3d.core.Tensor(transform_points(p.T_m2w, gen.shapes[p.key].vertices).astype(np.float32)),
                            o3d.core.Tensor(gen.shapes[p.key].faces.astype(np.uint32)))
    cam = gen.camera
    rays_c = depth[table][:, None] * pixel_rays(cam.K, cam.width, cam.height)[table]
    points = transform_points(np.linalg.inv(T_w2c), rays_c)
    to_lamp = lamp_w - points
    rays = np.hstack([points, to_lamp / np.linalg.norm(to_lamp, axis=1, keepdims=True)]).astype(np.float32)
    exact = world.test_occlusions(o3d.core.Tensor(rays), tnear=2.0).numpy()
    assert 0.02 < exact.mean() < 0.5  # the objects cast shadows on the table
    mapped = lit[table] < 0.5
    assert (mapped & exact).sum() / (mapped | exact).sum() > 0.9  # IoU of the shadows


def test_desk_distractors_are_varied_and_patterned(models, small_camera, tmp_path):
    shapes = scenes.distractor_shapes(np.random.default_rng(0), desk=True)
    sizes = np.array([np.ptp(m.vertices, axis=0) for m in shapes.values()])
    assert len(shapes) == 48 and sizes.max() <= 150 + 1e-6 and sizes.max(1).min() >= 10
    flat = sizes.min(1) / sizes.max(1)
    assert (flat < 0.2).any() and (flat > 0.9).any()  # plates and books beside balls and blobs

    def edges(clutter):  # per visible distractor, the image's edge strength inside it (its border left out)
        cfg = SynthConfig(scenes=1, images=2, distractors=20, noise="none", camera=small_camera, seed=2, clutter=clutter)
        out = []
        for v in scenes.render_views(models, cfg):
            lap = np.abs(cv2.Laplacian(cv2.cvtColor(v.rgb, cv2.COLOR_RGB2GRAY), cv2.CV_64F))
            for i, p in enumerate(v.placements):
                inside = cv2.erode((v.visible == i).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
                if not p.gt and inside.sum() > 40:
                    out.append(lap[inside].mean())
        assert len(out) >= 8
        return np.array(out)

    desk, plain = edges("desk"), edges("plain")
    assert np.median(desk) > 1.5 * np.median(plain) and np.mean(desk > np.percentile(plain, 95)) > 0.5


def test_a_record_without_a_newer_field_means_its_default(models, tmp_path):
    cfg = SynthConfig(scenes=2, seed=4)
    record = scenes._config_json(cfg, models)
    old = {k: v for k, v in record.items() if k != "randomise_appearance"}  # written before the field existed
    assert scenes.same_config(old, cfg, models) and scenes.same_config(record, cfg, models)
    assert not scenes.same_config(old, SynthConfig(scenes=2, seed=4, randomise_appearance=True), models)
    assert not scenes.same_config({**record, "seed": 5}, cfg, models)


def test_a_record_of_another_version_of_the_noise_preset_is_another_dataset(models):
    cfg = SynthConfig(scenes=2, seed=4)
    record = scenes._config_json(cfg, models)
    assert record["noise_model"]["sigma0_mm"] == DepthNoise.preset("structured-light").sigma0_mm
    retuned = {**record, "noise_model": {**record["noise_model"], "sigma0_mm": 2 * record["noise_model"]["sigma0_mm"]}}
    assert not scenes.same_config(retuned, cfg, models)
    assert not scenes.same_config({k: v for k, v in record.items() if k != "noise_model"}, cfg, models)


def test_atomic_overwrite_and_resume(models, small_camera, tmp_path, monkeypatch):
    cfg = SynthConfig(scenes=2, images=1, distractors=1, camera=small_camera, seed=5)
    out = tmp_path / "ds"
    reference = _files(generate_dataset(models, tmp_path / "ref", cfg))
    real = scenes._Generator.write_scene

    def killed_at_scene_1(self, scene_dir, scene_id, progress):
        if scene_id == 1:
            raise KeyboardInterrupt
        return real(self, scene_dir, scene_id, progress)

    monkeypatch.setattr(scenes._Generator, "write_scene", killed_at_scene_1)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(models, out, cfg)
    assert not out.exists() and (tmp_path / ".ds.partial" / "test" / "000000").is_dir()
    monkeypatch.setattr(scenes._Generator, "write_scene", real)
    assert _files(generate_dataset(models, out, cfg)) == reference
    assert not (tmp_path / ".ds.partial").exists()
    with pytest.raises(ConfigError, match="exists and is not empty; pass --overwrite"):
        generate_dataset(models, out, cfg)
    generate_dataset(models, out, SynthConfig(scenes=1, images=1, distractors=0, camera=small_camera, overwrite=True))
    assert not (out / "test" / "000001").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "ref"]


def test_lmo_gt_layout_reuses_the_real_poses(lmo_dir, tmp_path):
    cfg = SynthConfig(images=1, layout="lmo-gt", layout_file=str(lmo_dir / "test" / "000002" / "scene_gt.json"),
                      camera=str(lmo_dir / "camera.json"), distractors=2, objects=(1, 5, 6, 8), noise="none")
    out = generate_dataset(lmo_dir / "models", tmp_path / "ds", cfg)
    real = io.load_scene_gt(lmo_dir / "test" / "000002" / "scene_gt.json")
    written = io.load_scene_gt(out / "test" / "000000" / "scene_gt.json")[0]
    assert {g.obj_id for g in written} <= {1, 5, 6, 8}
    matches = [im for im, lst in real.items()
               if all(any(g.obj_id == r.obj_id and np.allclose(g.t, r.t, atol=1e-6) for r in lst) for g in written)]
    assert matches  # every written pose is a real pose of one frame
    info = io.load_scene_gt_info(out / "test" / "000000" / "scene_gt_info.json")[0]
    assert np.mean([i.visib_fract for i in info]) > 0.5
    # The table supports them: every object's lowest point lies 0-15 mm above the world plane z = 0.
    cam = io.load_scene_camera(out / "test" / "000000" / "scene_camera.json")[0]
    for g in written:
        pts_c = transform_points(g.T_m2c, io.load_model(lmo_dir / "models" / f"obj_{g.obj_id:06d}.ply").vertices)
        height = ((pts_c - cam.t_w2c) @ cam.R_w2c)[:, 2].min()
        assert 0.0 <= height < 15.0, (g.obj_id, height)


def _cli(argv, capsys):
    rc = cli.main(argv)
    return rc, capsys.readouterr().err


def test_cli_errors(models, tmp_path, capsys):
    base = ["synth", "--out", str(tmp_path / "o")]
    cases = [
        (["--models", str(tmp_path / "none")], "models folder .*none not found"),
        (["--models", str(models), "--objects", "1,9"], r"unknown object id\(s\) \[9\]"),
        (["--models", str(models), "--scenes", "0"], "--scenes must be an integer >= 1"),
        (["--models", str(models), "--images", "-2"], "--images must be an integer >= 1"),
        (["--models", str(models), "--layout", "lmo-gt"], "--layout expects 'random' or 'lmo-gt FILE'"),
        (["--models", str(models), "--upright", "1.5"], r"--upright must lie in \[0, 1\], got 1.5"),
        (["--models", str(models), "--packing", "0"], "--packing must be > 0, got 0.0"),
        (["--models", str(models), "--elevation", "60", "10"], r"elevation range must lie in \(0, 90\]"),
        (["--models", str(models), "--layout", "lmo-gt", str(tmp_path / "gt.json")], r"gt\.json.*not found"),
    ]
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "obj_000001.ply").write_text("not a mesh")
    cases.append((["--models", str(broken)], r"obj_000001\.ply: mesh has no vertices"))
    for args, message in cases:
        rc, err = _cli(base + args, capsys)
        assert rc == 2 and err.count("\n") == 1 and err.startswith("patchvote synth: error:"), err
        assert __import__("re").search(message, err), (message, err)
    assert not (tmp_path / "o").exists()


def test_cli_demo_objects_and_synth(tmp_path, capsys, small_camera):
    assert cli.main(["demo-objects", "--out", str(tmp_path / "m")]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "m")
    assert cli.main(["synth", "--models", str(tmp_path / "m"), "--out", str(tmp_path / "d"), "--images", "1",
                     "--objects", "2,3", "--instances", "2", "--distractors", "0", "--camera", small_camera,
                     "--noise", "none", "--seed", "4"]) == 0
    gts = io.load_scene_gt(tmp_path / "d" / "test" / "000000" / "scene_gt.json")[0]
    assert {g.obj_id for g in gts} <= {2, 3} and len(gts) <= 4 and sorted(io.load_models_info(tmp_path / "d" / "models" / "models_info.json")) == [2, 3]
    saved = json.loads((tmp_path / "d" / "synth_config.json").read_text())
    assert saved["seed"] == 4 and saved["objects"] == [2, 3]
