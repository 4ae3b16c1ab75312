"""The objectness head: trained on rendered scenes of the object among clutter, it tells the object's
patches from the clutter's; trained on a number of scenes, the same head every time; saved beside the
network, refused when the network changed."""
from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh
from safetensors.torch import load_file, save_file

from patchvote.errors import CheckpointError, ConfigError
from patchvote.estimate import EstimatorConfig, PatchVoteEstimator, VoteConfig
from patchvote.geometry.camera import LM_K, depth_to_cloud
from patchvote.geometry.mesh import Mesh
from patchvote.geometry.se3 import make_T
from patchvote.objectness import FILE, train_objectness, trained_head
from patchvote.patches import cut_patches
from patchvote.synth.render import Renderer
from patchvote.train.data import IMAGE_SIZE


@pytest.fixture(scope="module")
def with_head(part_checkpoints, tmp_path_factory):
    """A copy of the part's checkpoint with an objectness head trained on 200 scenes, through the CLI."""
    root = tmp_path_factory.mktemp("objectness")
    shutil.copytree(part_checkpoints / "obj_000001", root / "obj_000001")
    res = _objectness_cli(root, "--scenes", "200")
    assert res.returncode == 0, res.stderr
    assert "AUROC on held-out scenes" in res.stdout and (root / "obj_000001" / FILE).is_file()
    return root


def _objectness_cli(root, *budget: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "patchvote", "objectness", "--checkpoints", str(root), *budget, "--quiet"],
                          capture_output=True, text=True, timeout=600)


def _box(extents) -> Mesh:
    tm = trimesh.creation.box(extents)
    return Mesh(np.array(tm.vertices), np.array(tm.faces, dtype=np.int64), np.array(tm.vertex_normals))


def test_the_objects_patches_score_higher_than_the_boxes_around_it(with_head):
    estimator = PatchVoteEstimator.load(with_head)
    o = estimator.objects[1]
    assert o.objectness is not None
    d = o.info.diameter
    renderer = Renderer({"part": o.mesh, "box": _box((70, 50, 90)), "slab": _box((120, 80, 20))})
    rng = np.random.default_rng(3)
    scores = {"part": [], "box": [], "slab": []}
    for i in range(4):  # the part between a box and a slab, at 600-800 mm
        c = np.array([rng.uniform(-40, 40), rng.uniform(-30, 30), rng.uniform(600, 800)])
        turn = lambda: trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]  # noqa: E731
        instances = [("part", make_T(turn(), c)), ("box", make_T(turn(), c + (1.1 * d, 0, 0))),
                     ("slab", make_T(turn(), c + (-1.1 * d, 0.2 * d, 0)))]
        rend = renderer.render(LM_K, *IMAGE_SIZE, instances)
        points, pixels = depth_to_cloud(rend.depth, LM_K)
        seen = rend.visible[pixels[:, 1], pixels[:, 0]]
        p = cut_patches(points, d, o.cfg.patch, rng, patches=160)
        f = torch.from_numpy
        with torch.inference_mode():
            fused = o.net.fused(f(p.inputs), torch.arange(len(p)), f(p.neighbours), f(p.omega), f(p.geometry))
            prob = torch.sigmoid(o.objectness(fused)).numpy()
        owner = seen[np.argmin(np.linalg.norm(points[None] - p.centres[:, None], axis=-1), axis=1)]
        for k, name in enumerate(("part", "box", "slab")):
            scores[name] += prob[owner == k].tolist()
    part, clutter = np.mean(scores["part"]), np.mean(scores["box"] + scores["slab"])
    assert part > clutter + 0.15, (part, clutter)


def test_whole_scene_votes_carry_the_objectness_and_it_can_be_switched_off(with_head, part_scenes):
    from patchvote.bop.dataset import BopDataset
    from patchvote.segment.masks import target_cloud

    from patchvote.segment.sources import open_mask_source

    ds = BopDataset(part_scenes)
    fr = next(ds.frames())
    on = PatchVoteEstimator.load(with_head)  # on by default
    off = PatchVoteEstimator.load(with_head, config=EstimatorConfig(votes=VoteConfig(objectness=False)))
    (scene,) = open_mask_source("none", ds).masks(fr, [1])  # the part's two instances among distractors
    cloud = target_cloud(fr.depth, fr.K, scene.mask, None)
    p_on, _, w_on = on.vote(1, cloud, whole_scene=True)
    p_off, _, w_off = off.vote(1, cloud, whole_scene=True)
    p_segment, _, w_segment = on.vote(1, cloud)
    M = len(w_on) // len(p_on)
    per_patch_on, per_patch_off = w_on.reshape(-1, M).sum(1), w_off.reshape(-1, M).sum(1)
    assert np.allclose(per_patch_off, 1.0)  # without it, each patch has one vote's worth
    assert np.allclose(w_segment.reshape(-1, M).sum(1), 1.0)  # and in a segment too
    # with it, its objectness over that of the m most object-like patches: at most 1, and varying
    assert (per_patch_on <= 1 + 1e-9).all() and (per_patch_on > 0).all() and per_patch_on.std() > 0.01
    assert (per_patch_on > 1 - 1e-9).any() and (per_patch_on < 0.5).any()  # the distractors' patches


def test_a_number_of_scenes_trains_the_same_head_every_time_a_number_of_minutes_what_fits(with_head, tmp_path):
    shutil.copytree(with_head / "obj_000001", tmp_path / "obj_000001")
    folder = tmp_path / "obj_000001"
    first = train_objectness(folder, scenes=12, progress=False)
    head = load_file(str(folder / FILE))
    again = train_objectness(folder, scenes=12, progress=False)
    assert first["steps"] == again["steps"] == 12 and first["budget"] == again["budget"] == "12 scenes"
    assert all(torch.equal(head[k], v) for k, v in load_file(str(folder / FILE)).items())  # bit for bit
    assert first["auroc"] == again["auroc"]
    timed = train_objectness(folder, minutes=0.1, progress=False)
    assert timed["budget"] == "0.1 min" and timed["steps"] >= 1 and 6 <= timed["seconds"] < 60
    assert trained_head(folder) == {"steps": timed["steps"], "seconds": round(timed["seconds"], 1),
                                    "auroc": round(timed["auroc"], 4), "budget": "0.1 min"}


def test_a_budget_of_both_scenes_and_minutes_or_of_no_scenes_is_refused(with_head, tmp_path):
    res = _objectness_cli(with_head, "--scenes", "10", "--minutes", "1")
    assert res.returncode == 2 and "not allowed with argument" in res.stderr
    res = _objectness_cli(with_head, "--scenes", "0")
    assert res.returncode != 0 and "--scenes must be an integer >= 1, got 0" in res.stderr and "Traceback" not in res.stderr
    with pytest.raises(ConfigError, match="not both"):
        train_objectness(with_head / "obj_000001", scenes=10, minutes=1.0)


def test_trained_head_records_its_training_and_goes_stale_with_the_weights(with_head, tmp_path):
    head = trained_head(with_head / "obj_000001")
    assert head["steps"] == 200 and head["budget"] == "200 scenes" and head["seconds"] > 0 and 0.5 < head["auroc"] <= 1
    shutil.copytree(with_head / "obj_000001", tmp_path / "obj_000001")
    weights = tmp_path / "obj_000001" / "weights.safetensors"
    state = load_file(str(weights))
    key = next(iter(state))
    state[key] = state[key] + 1e-3
    save_file(state, str(weights), metadata={"format_version": "1"})
    assert trained_head(tmp_path / "obj_000001") is None  # other weights: a head to train again
    (tmp_path / "obj_000001" / FILE).unlink()
    assert trained_head(tmp_path / "obj_000001") is None


def test_a_head_of_other_network_weights_is_refused(with_head, tmp_path):
    shutil.copytree(with_head / "obj_000001", tmp_path / "obj_000001")
    weights = tmp_path / "obj_000001" / "weights.safetensors"
    state = load_file(str(weights))
    key = next(iter(state))
    state[key] = state[key] + 1e-3  # as a retrained network's: other weights, the head not retrained
    save_file(state, str(weights), metadata={"format_version": "1"})
    with pytest.raises(CheckpointError, match="trained on other network weights"):
        PatchVoteEstimator.load(tmp_path)
    (tmp_path / "obj_000001" / FILE).write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="unreadable objectness head"):
        PatchVoteEstimator.load(tmp_path)
