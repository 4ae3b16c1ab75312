import numpy as np
import pytest

from patchvote.baselines import PPFConfig, PPFEstimator
from patchvote.bop.io import load_model
from patchvote.errors import BopFormatError, ConfigError
from patchvote.estimate import Target

from tests.baselines.views import BLOCK_ID, K, add, pose, render_cloud

CONFIG = PPFConfig(model_points=300, dense_points=5000)


@pytest.fixture(scope="module")
def block(block_models):
    models_dir, mesh, diameter = block_models
    return PPFEstimator.from_models(models_dir, None, CONFIG), mesh, diameter


def test_block_pose_within_add_01d(block):
    est, mesh, d = block
    T = pose((30, -50, 20), (40, -30, 800))
    depth, cloud = render_cloud(mesh, [T])
    poses = est.estimate(depth, K, [Target(BLOCK_ID, cloud=cloud)])
    assert len(poses) == 1 and not est.skips
    assert add(poses[0].T_m2c, T, mesh) < 0.1 * d
    assert 0.5 < poses[0].score <= 1.0
    assert set(poses[0].timings) == {"detect", "icp", "verify", "cloud"}
    assert poses[0].votes > 0
    # kept by ICP fitness, scored against the whole frame too: the same cloud before a depth image that
    # lies behind it (the pose's free space seen through) gives the same pose, scored near 0
    behind = est.estimate(np.where(depth > 0, depth + 0.3 * d, 0), K, [Target(BLOCK_ID, cloud=cloud)])
    assert np.allclose(behind[0].T_m2c, poses[0].T_m2c) and behind[0].score < 0.1 * poses[0].score


def test_real_lm_model_pose_within_add_01d(lmo_models):
    est = PPFEstimator.from_models(lmo_models, [6], CONFIG)
    mesh = load_model(lmo_models / "obj_000006.ply")
    T = pose((100, 20, -40), (-60, 40, 900))
    depth, cloud = render_cloud(mesh, [T])
    poses = est.estimate(depth, K, [Target(6, cloud=cloud)])
    assert len(poses) == 1
    assert add(poses[0].T_m2c, T, mesh) < 0.1 * est.models[6][0].diameter


def test_two_instances_give_two_poses(block):
    est, mesh, d = block
    Ts = [pose((20, 30, 0), (-90, 0, 800)), pose((-40, 10, 60), (90, 10, 850))]
    depth, cloud = render_cloud(mesh, Ts)
    poses = est.estimate(depth, K, [Target(BLOCK_ID, cloud=cloud, max_instances=2)])
    assert len(poses) == 2
    errors = np.array([[add(p.T_m2c, T, mesh) for T in Ts] for p in poses])
    assert sorted(errors.argmin(axis=1).tolist()) == [0, 1]  # one pose for each instance
    assert errors.min(axis=1).max() < 0.1 * d
    assert poses[0].score >= poses[1].score


def test_unknown_object_and_too_few_points_are_skipped(block):
    est, mesh, _ = block
    depth, cloud = render_cloud(mesh, [pose((0, 0, 0), (0, 0, 800))])
    huddle = cloud[:1] + np.random.default_rng(0).normal(0, 0.1, (80, 3))  # 80 points within a voxel
    poses = est.estimate(depth, K, [Target(99, cloud=cloud), Target(BLOCK_ID, cloud=cloud[:20]), Target(BLOCK_ID, cloud=huddle)])
    assert poses == []
    reasons = [s.reason for s in est.skips]
    assert len(reasons) == 3
    assert "unknown object id 99" in reasons[0]
    assert "at least 50" in reasons[1]
    assert "after sampling" in reasons[2]


def test_bad_config_and_unknown_model_raise(block_models):
    with pytest.raises(ConfigError, match="keypoint_fraction"):
        PPFConfig(keypoint_fraction=0)
    with pytest.raises(BopFormatError, match=r"object id\(s\) \[3\]"):
        PPFEstimator.from_models(block_models[0], [3], CONFIG)
