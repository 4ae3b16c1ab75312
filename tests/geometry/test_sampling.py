import numpy as np
from patchvote.geometry.sampling import estimate_normals, farthest_point_sampling


def _brute_fps(points, m, start):
    chosen = [start]
    d = np.linalg.norm(points - points[start], axis=1)
    for _ in range(m - 1):
        nxt = int(np.argmax(d))
        chosen.append(nxt)
        d = np.minimum(d, np.linalg.norm(points - points[nxt], axis=1))
    return np.array(chosen)


def test_fps_matches_brute_force():
    rng = np.random.default_rng(0)
    points = rng.normal(0, 50, (500, 3))
    idx = farthest_point_sampling(points, 40, start=7)
    assert len(set(idx.tolist())) == 40
    assert np.array_equal(idx, np.sort(_brute_fps(points, 40, 7)))
    assert np.array_equal(farthest_point_sampling(points, 600), np.arange(500))


def test_normals_of_a_plane_face_the_camera():
    rng = np.random.default_rng(3)
    xy = rng.uniform(-50, 50, (400, 2))
    points = np.c_[xy, 800 + 0.3 * xy[:, 0]]  # a tilted plane in front of the camera
    n = estimate_normals(points, radius=15.0)
    expected = np.array([0.3, 0.0, -1.0]) / np.linalg.norm([0.3, 0, -1])
    assert np.all(n @ expected > 0.999)
