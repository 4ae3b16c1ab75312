"""Objects found in the whole scene, without masks (``--masks none``): the scene source, the places of
the back-end, the places shared among objects, and what the runner says of each object asked for."""
from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest

from patchvote.bop.dataset import BopDataset
from patchvote.bop.results import read_results
from patchvote.estimate import FrameContext, PatchVoteEstimator
from patchvote.pipeline import CROP, Backend, Hypothesis, Segment
from patchvote.pose_error import add_or_adi
from patchvote.runner import MethodSpec, estimate_dataset, estimate_in_frame
from patchvote.segment.sources import Detection, MaskSource, WholeScene, open_mask_source
from patchvote.synth.scenes import SynthConfig, generate_dataset


@pytest.fixture(scope="module")
def estimator(part_checkpoints):
    return PatchVoteEstimator.load(part_checkpoints)


@pytest.fixture(scope="module")
def twins(part_models, tmp_path_factory):
    """Frames of the part in blue (object 2) among distractors, whose models folder also holds the same
    part in red as object 1: two objects only their colour tells apart (the same geometry: equal scores
    without colour, object 1 first), one instance of object 2 in each frame."""
    import trimesh

    from patchvote.bop.io import load_models_info, save_models_info

    models = tmp_path_factory.mktemp("twin-models")
    info = load_models_info(part_models / "models_info.json")[1]
    for obj_id, colour in ((1, (200, 30, 30, 255)), (2, (30, 60, 200, 255))):
        part = trimesh.load(part_models / "obj_000001.ply")
        part.visual.vertex_colors = np.tile(colour, (len(part.vertices), 1))
        part.export(models / f"obj_{obj_id:06d}.ply")
    save_models_info(models / "models_info.json", {1: info, 2: info})
    root = generate_dataset(models, tmp_path_factory.mktemp("twins") / "twins",
                            SynthConfig(scenes=1, images=2, objects=(2,), distractors=3, distance_mm=(500.0, 800.0), seed=5))
    shutil.copy(models / "obj_000001.ply", root / "models" / "obj_000001.ply")  # a model of the dataset, not in view
    shutil.copy(models / "models_info.json", root / "models" / "models_info.json")
    return root


def _hits(estimates, instances, pts, d) -> set[int]:
    return {j for e in estimates for j, inst in enumerate(instances)
            if add_or_adi(e.R, e.t, inst.T_m2c[:3, :3], inst.T_m2c[:3, 3], pts, False) < 0.1 * d}


def test_the_scene_is_the_depth_less_the_support_plane(part_scenes):
    ds = BopDataset(part_scenes)
    fr = next(ds.frames())
    source = open_mask_source("none", ds)
    assert isinstance(source, WholeScene)
    (det,) = source.masks(fr, [1], counts={1: 2})
    assert det.whole_scene and det.instances == 2 and det.segment is None
    valid = fr.depth > 0
    objects = np.logical_or.reduce([i.mask_visib for i in fr.instances])
    assert (det.mask & objects).sum() >= 0.8 * objects.sum()  # the objects stay (but their lowest 0.06 d) ...
    assert det.mask.sum() < 0.5 * valid.sum()  # ... the table goes
    # No plane found (too few pixels for one: a 300-pixel piece of an object): the scene is every valid pixel.
    piece = np.zeros_like(objects)
    r, c = np.argwhere(fr.instances[0].mask_visib)[0]
    piece[r: r + 15, c: c + 20] = True
    alone = fr.__class__(fr.scene_id, fr.im_id, fr.K, None, np.where(piece, fr.depth, 0), fr.instances)
    (det,) = source.masks(alone, [1])
    assert np.array_equal(det.mask, alone.depth > 0)


def test_places_group_hypotheses_by_where_they_put_the_object(estimator, part_scenes):
    ds = BopDataset(part_scenes)
    fr = next(ds.frames())
    model, d = estimator.objects[1].model, estimator.objects[1].info.diameter
    a, b = fr.instances[0].T_m2c, fr.instances[1].T_m2c
    nudge = np.eye(4)
    nudge[:3, 3] = (0.05 * d, 0, 0)
    hyps = [Hypothesis(a, 0.5), Hypothesis(nudge @ a, 0.3), Hypothesis(b, 0.2)]
    cloud = np.concatenate([model.cloud.points @ T[:3, :3].T + T[:3, 3] for T in (a, b)])
    scene = Segment(cloud, 2, FrameContext(fr.depth, fr.K), d, whole_scene=True)
    places = Backend().places(model, hyps, scene)
    assert [len(h) for h, _ in places] == [2, 1]  # the first two put the object at one place
    for (group, place), T in zip(places, (a, b)):
        near = np.linalg.norm(place.cloud - T[:3, 3], axis=1)
        assert near.max() < d and len(place.cloud) >= 0.9 * len(model.cloud.points)  # that instance's points, all
        assert not place.whole_scene and place.max_instances == 1
    assert CROP < 0.5


def test_without_masks_both_instances_are_found_in_the_whole_scene(estimator, part_checkpoints, part_scenes, tmp_path):
    ds = BopDataset(part_scenes)
    d = estimator.objects[1].info.diameter
    pts = estimator.objects[1].model.points
    source = open_mask_source("none", ds)
    found = []
    for fr in ds.frames():
        shown = [i for i in fr.instances if i.info.visib_fract > 0.5]
        estimates, skips, times = estimate_in_frame(fr, source, estimator, {1: 2})
        assert len(estimates) <= 2 and not skips
        assert "places" in times[0]["stages"]
        found.append(len(_hits(estimates, shown, pts, d)) / max(len(shown), 1))
    assert np.mean(found) >= 0.3, found  # with masks the same network finds about half (test_estimator.py)
    # Through the command line, with a least score: fewer poses, each missing one said.
    cli = [sys.executable, "-m", "patchvote", "estimate", "--dataset", str(part_scenes), "--quiet", "--masks", "none",
           "--checkpoints", str(part_checkpoints)]
    every = subprocess.run(cli + ["--out", str(tmp_path / "3dpvnet_part-test.csv")], capture_output=True, text=True)
    assert every.returncode == 0, every.stderr
    rows = read_results(tmp_path / "3dpvnet_part-test.csv")
    cut = max(r.score for r in rows) - 1e-6
    few = subprocess.run(cli + ["--out", str(tmp_path / "few" / "3dpvnet_part-test.csv"), "--min-score", f"{cut}"],
                         capture_output=True, text=True)
    assert few.returncode == 0, few.stderr
    kept = read_results(tmp_path / "few" / "3dpvnet_part-test.csv")
    assert len(kept) == 1 and kept[0].score >= cut
    assert "below --min-score" in few.stdout
    bad = subprocess.run(cli + ["--out", str(tmp_path / "bad" / "3dpvnet_part-test.csv"), "--min-score", "2"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "--min-score: expected a score in [0, 1], got 2" in bad.stderr


@pytest.mark.parametrize("colour", [False, True])
def test_one_instance_is_not_given_to_two_objects(twins, tmp_path, colour):
    """Two objects of one shape, one instance in view: the whole scene gives it to one of them only, and
    with the verification's colour factor to the one of its colour."""
    settings = () if colour else ("verify.colour_tolerance=0",)
    out = tmp_path / "ppf-backend_twins-test.csv"
    s = estimate_dataset(twins, MethodSpec("ppf-backend", str(twins / "models"), (1, 2), settings), "none", out,
                         instances=1, progress=False)
    assert s.images == 2 and not s.failed
    rows, owners = read_results(out), []
    for fr in BopDataset(twins).frames():
        d = 0.1 * 90  # mm, a tenth of the part's diameter
        there = [r for r in rows if r.im_id == fr.im_id and np.linalg.norm(r.t - fr.instances[0].T_m2c[:3, 3]) < d]
        assert len(there) <= 1, there  # the instance went to one object, not to both
        owners += [r.obj_id for r in there]
    assert owners
    if colour:
        assert set(owners) == {2}, owners  # the blue part's pose is the blue object's
    assert s.estimates + len(s.skips) == 4  # each object of each frame: a pose or a skip with its reason


class _OneSegmentForAll(MaskSource):
    """A class-agnostic source offering the first instance's visible mask to every object."""

    name = "json"

    def masks(self, frame, obj_ids, counts=None):
        return [Detection(o, frame.instances[0].mask_visib, 1.0, segment=0, instances=1) for o in sorted(obj_ids)]


def test_an_object_whose_segments_went_to_others_gets_a_skip(twins):
    from patchvote.baselines.ppf import PPFEstimator

    ds = BopDataset(twins)
    estimator = PPFEstimator.from_models(twins / "models", [1, 2], backend=True)
    fr = ds.frame(0, 0)
    found, skips, _ = estimate_in_frame(fr, _OneSegmentForAll(), estimator, {1: 1, 2: 1})
    assert len(found) == 1
    (skip,) = [s for s in skips if s.obj_id != found[0].obj_id]
    assert "went to other objects, whose poses there scored higher" in skip.reason
    low, low_skips, _ = estimate_in_frame(fr, _OneSegmentForAll(), estimator, {1: 1, 2: 1}, min_score=1.0)
    assert low == [] and any("below --min-score 1" in s.reason for s in low_skips)

@pytest.fixture(scope="module")
def two_parts(part_models, tmp_path_factory):
    """Frames of two different parts (the L-block, 1; a T-shaped bracket, 2) among distractors."""
    import trimesh

    from patchvote.bop.io import load_models_info, save_models_info
    from patchvote.geometry.mesh import load_mesh
    from patchvote.synth.objects import compute_model_info

    models = tmp_path_factory.mktemp("two-models")
    shutil.copy(part_models / "obj_000001.ply", models / "obj_000001.ply")
    stem = trimesh.creation.box(extents=(20, 20, 80))
    bar = trimesh.creation.box(extents=(70, 20, 15))
    bar.apply_translation((10, 0, 47))
    bracket = trimesh.util.concatenate([stem, bar])
    bracket.apply_translation(-bracket.bounds.mean(axis=0))
    bracket.export(models / "obj_000002.ply")
    info = load_models_info(part_models / "models_info.json")
    save_models_info(models / "models_info.json", {1: info[1], 2: compute_model_info(load_mesh(models / "obj_000002.ply"))})
    return generate_dataset(models, tmp_path_factory.mktemp("two") / "two",
                            SynthConfig(scenes=1, images=3, distractors=2, distance_mm=(500.0, 700.0), seed=7))


def test_without_masks_two_objects_are_found_in_one_frame(two_parts, tmp_path):
    out = tmp_path / "ppf-backend_two-test.csv"
    s = estimate_dataset(two_parts, MethodSpec("ppf-backend", str(two_parts / "models")), "none", out, progress=False)
    assert s.images == 3 and not s.failed
    ds, rows = BopDataset(two_parts), read_results(out)
    both = 0
    for fr in ds.frames():
        right = {r.obj_id for r in rows if r.im_id == fr.im_id for i in fr.instances if i.obj_id == r.obj_id
                 and add_or_adi(r.R, r.t, i.T_m2c[:3, :3], i.T_m2c[:3, 3], ds.model(r.obj_id).vertices, False)
                 < 0.1 * ds.models_info[r.obj_id].diameter}
        both += right == {1, 2}
    assert both >= 1  # in at least one frame, each object's pose is right, from the depth alone
