import numpy as np
from scipy.spatial import cKDTree

from patchvote import patches
from patchvote.config import PatchConfig
from patchvote.patches import ball_samples, cut_patches


def _cloud(rng, n=3000):
    return rng.normal(size=(n, 3)) * [40.0, 25.0, 5.0] + [10.0, -30.0, 800.0]


def test_ball_samples_are_the_balls_of_a_kd_tree():
    rng = np.random.default_rng(0)
    points = _cloud(rng)
    centres = points[rng.choice(len(points), 150, replace=False)]  # blocks of centres, each against its x-slab
    index, size = ball_samples(points, centres, 12.0, 64, rng)
    balls = cKDTree(points).query_ball_point(centres, 12.0)
    assert index.shape == (150, 64) and np.array_equal(size, [len(b) for b in balls])
    assert (size < 64).any() and (size > 64).any()
    for row, s, ball in zip(index, size, balls):
        got = row[: min(s, 64)]
        assert len(np.unique(got)) == len(got) and set(got) <= set(ball)
        if s <= 64:
            assert set(got) == set(ball) and not row[s:].any()


def test_ball_samples_in_blocks_are_those_in_one(monkeypatch):
    points = _cloud(np.random.default_rng(3))
    centres = points[:50]
    whole = ball_samples(points, centres, 12.0, 64, np.random.default_rng(4))
    monkeypatch.setattr(patches, "_BLOCK", 7 * len(points))  # 8 blocks of 7 centres, the last of 1
    blocks = ball_samples(points, centres, 12.0, 64, np.random.default_rng(4))
    assert np.array_equal(whole[0], blocks[0]) and np.array_equal(whole[1], blocks[1])


def test_ball_samples_draw_every_point_of_a_large_ball_alike():
    rng = np.random.default_rng(1)
    points = _cloud(rng, 600)
    centre = points[:1]
    size = int(ball_samples(points, centre, 30.0, 600, rng)[1][0])
    counts = np.zeros(len(points))
    for _ in range(2000):
        index, _ = ball_samples(points, centre, 30.0, 16, rng)
        counts[index[0]] += 1
    drawn = counts[counts > 0]
    assert len(drawn) == size > 100
    expected = 2000 * 16 / size
    assert abs(drawn.mean() - expected) < 1e-9 and drawn.std() < 0.25 * expected  # binomial: ~0.13


def test_small_balls_are_filled_with_their_own_points():
    rng = np.random.default_rng(2)
    points = _cloud(rng, 400)
    cfg = PatchConfig(radius=0.1, points=64, patches=20, neighbours=4, min_points=5)
    p = cut_patches(points, 100.0, cfg, rng)
    assert len(p) > 0 and p.inputs.shape == (len(p), 64, 3)
    # every patch point lies in its 10 mm ball (2 r from the centroid at most), small balls repeat points
    assert np.linalg.norm(p.inputs, axis=-1).max() <= 2.0 + 1e-6
    assert any(len(np.unique(x, axis=0)) < 64 for x in p.inputs)
