import numpy as np
from patchvote.geometry.sampling import estimate_normals, farthest_point_sampling, voxel_cells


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


def test_voxel_cells_number_voxels_as_a_row_sort_does():
    rng = np.random.default_rng(1)
    points = np.r_[rng.normal(0, 80, (3000, 3)), [[-250.0, 3.0, 900.0]] * 5]  # negative cells, repeats
    for size in (0.5, 7.0, 300.0):
        keys, inverse = np.unique(np.floor(points / size).astype(np.int64), axis=0, return_inverse=True)
        cells, count = voxel_cells(points, size)
        assert count == len(keys) and np.array_equal(cells, inverse.reshape(-1))
    assert voxel_cells(np.zeros((0, 3)), 1.0)[1] == 0
    assert voxel_cells(np.zeros((4, 3)), 1.0)[1] == 1


def test_normals_of_a_plane_face_the_camera():
    rng = np.random.default_rng(3)
    xy = rng.uniform(-50, 50, (400, 2))
    points = np.c_[xy, 800 + 0.3 * xy[:, 0]]  # a tilted plane in front of the camera
    n = estimate_normals(points, radius=15.0)
    expected = np.array([0.3, 0.0, -1.0]) / np.linalg.norm([0.3, 0, -1])
    assert np.all(n @ expected > 0.999)
