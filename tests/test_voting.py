"""Vote aggregation: the vote formula, K-means in pose space with merging, chordal mean."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from patchvote.geometry.rotations import rotation_angle
from patchvote.geometry.se3 import invert, make_T
from patchvote.voting import ClusterConfig, chordal_mean, cluster_votes, votes

D = 150.0


def _noisy(T: np.ndarray, n: int, rng, deg: float = 3.0, mm: float = 3.0) -> np.ndarray:
    R = Rotation.from_rotvec(rng.normal(size=(n, 3)) * np.radians(deg)).as_matrix() @ T[:3, :3]
    return make_T(R, T[:3, 3] + rng.normal(size=(n, 3)) * mm)


def _random(n: int, rng) -> np.ndarray:
    R = Rotation.random(n, random_state=rng).as_matrix()
    return make_T(R, rng.uniform([-200, -200, 500], [200, 200, 1200], size=(n, 3)))


def test_vote_formula_inverts_the_patch_chain():
    rng = np.random.default_rng(0)
    T_m2c = _random(1, rng)[0]
    T_g2l = _random(5, rng)
    T_l2o = invert(T_m2c)[None] @ invert(T_g2l)  # the ground truth a perfect network predicts
    np.testing.assert_allclose(votes(T_g2l, T_l2o), np.broadcast_to(T_m2c, (5, 4, 4)), atol=1e-9)


def test_chordal_mean_of_symmetric_spread_is_the_centre():
    rng = np.random.default_rng(1)
    R0 = Rotation.random(random_state=rng).as_matrix()
    a = Rotation.from_rotvec([[0.3, 0, 0], [-0.3, 0, 0], [0, 0.2, 0], [0, -0.2, 0]]).as_matrix() @ R0
    np.testing.assert_allclose(chordal_mean(a), R0, atol=1e-9)


def test_clusters_find_one_instance_among_outliers():
    rng = np.random.default_rng(2)
    truth = _random(1, rng)[0]
    P = np.concatenate([_noisy(truth, 15, rng), _random(60, rng)])
    clusters = cluster_votes(P, D, ClusterConfig(), np.random.default_rng(0))
    best = clusters[0]
    assert best.support >= 12
    assert np.degrees(rotation_angle(best.T_m2c[:3, :3].T @ truth[:3, :3])) < 3
    assert np.linalg.norm(best.T_m2c[:3, 3] - truth[:3, 3]) < 3


def test_two_instances_give_two_clusters_and_duplicates_merge():
    rng = np.random.default_rng(3)
    a, b = _random(2, rng)
    P = np.concatenate([_noisy(a, 20, rng), _noisy(b, 14, rng), _random(30, rng)])
    clusters = cluster_votes(P, D, ClusterConfig(K=32), np.random.default_rng(0))
    top = clusters[:2]
    found = [min(np.linalg.norm(c.T_m2c[:3, 3] - x[:3, 3]) for c in top) for x in (a, b)]
    assert max(found) < 5
    # no third cluster lies on either instance: the seeds that fell there were merged
    for c in clusters[2:]:
        assert min(np.linalg.norm(c.T_m2c[:3, 3] - x[:3, 3]) for x in (a, b)) > 0.1 * D or c.support < 5


def test_min_votes_drops_small_clusters_and_empty_input():
    rng = np.random.default_rng(4)
    assert cluster_votes(np.zeros((0, 4, 4)), D, ClusterConfig(), rng) == []
    clusters = cluster_votes(_random(20, rng), D, ClusterConfig(min_votes=3), rng)
    assert all(c.support >= 3 for c in clusters)


def test_weights_decide_which_cluster_wins_and_unit_weights_change_nothing():
    rng = np.random.default_rng(5)
    a, b = _random(2, rng)
    P = np.concatenate([_noisy(a, 12, rng), _noisy(b, 8, rng)])
    plain = cluster_votes(P, D, ClusterConfig(), np.random.default_rng(0))
    ones = cluster_votes(P, D, ClusterConfig(), np.random.default_rng(0), np.ones(len(P)))
    assert [c.support for c in plain] == [c.support for c in ones]
    np.testing.assert_allclose(plain[0].T_m2c, ones[0].T_m2c)
    # the 8 votes of b made confident (weight 1) and the 12 of a doubtful (0.25): b comes first
    w = np.r_[np.full(12, 0.25), np.ones(8)]
    weighted = cluster_votes(P, D, ClusterConfig(), np.random.default_rng(0), w)
    assert np.linalg.norm(weighted[0].T_m2c[:3, 3] - b[:3, 3]) < 5
    assert weighted[0].support == pytest.approx(8.0) and weighted[1].support == pytest.approx(3.0)
    # votes of zero weight support nothing
    only_b = cluster_votes(P, D, ClusterConfig(), np.random.default_rng(0), np.r_[np.zeros(12), np.ones(8)])
    assert all(np.linalg.norm(c.T_m2c[:3, 3] - a[:3, 3]) > 5 for c in only_b)


def test_weighted_seeds_find_the_few_heavy_votes_among_many_light_ones():
    rng = np.random.default_rng(6)
    truth = _random(1, rng)[0]
    clutter = np.concatenate([_noisy(T, 40, rng) for T in _random(30, rng)])  # 30 places agreeing a little each
    P = np.concatenate([_noisy(truth, 6, rng), clutter])  # an object's 6 confident votes in a scene's clutter
    w = np.r_[np.full(6, 2.0), np.full(len(clutter), 0.05)]

    def found(weighted: bool) -> int:
        cfg = ClusterConfig(K=16, weighted_seeds=weighted)
        return sum(any(np.linalg.norm(c.T_m2c[:3, 3] - truth[:3, 3]) < 5 for c in
                       cluster_votes(P, D, cfg, np.random.default_rng(seed), w)) for seed in range(20))

    assert found(True) >= 10 and found(False) <= 2  # of 20 draws; uniform: 16 seeds of 1206 votes rarely fall on the 6
