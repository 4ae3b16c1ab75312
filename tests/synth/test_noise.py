import dataclasses

import numpy as np
import pytest
import trimesh

from patchvote.errors import ConfigError
from patchvote.geometry.mesh import Mesh
from patchvote.synth.noise import DepthNoise, apply_depth_noise
from patchvote.synth.render import Renderer
from patchvote.geometry.se3 import make_T

W, H = 640, 480
K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])  # LineMOD's camera; the
# disparity quantisation depends on fx, so the figures hold at the full resolution


def _renderer(extents=(4000.0, 4000.0, 10.0)) -> Renderer:
    tm = trimesh.creation.box(extents)
    return Renderer({"slab": Mesh(np.array(tm.vertices), np.array(tm.faces), np.array(tm.vertex_normals))})


def _plane(r: Renderer, z: float, tilt_deg: float = 0.0):
    a = np.deg2rad(tilt_deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    out = r.render(K, W, H, [("slab", make_T(R, [0, 0, z + 5.0]))])
    return out.depth, out.normals


def test_sigma_grows_with_distance_as_specified():
    # Axial noise alone (no quantisation): the standard deviation on a frontal plane is sigma(z).
    r = _renderer()
    noise = dataclasses.replace(DepthNoise.preset("structured-light"), disparity_step_px=0.0)
    stds = []
    for z in (500.0, 1000.0, 1500.0):
        depth, normals = _plane(r, z)
        assert np.allclose(depth, z, atol=1e-3)
        noisy = apply_depth_noise(depth, normals, K, noise, np.random.default_rng(0))
        valid = noisy > 0
        assert valid.mean() > 0.99
        assert abs(np.mean(noisy[valid]) - z) < 0.02 + 1e-4 * z
        stds.append(float(np.std(noisy[valid])))
    assert noise.sigma(500.0) == pytest.approx(0.41) and noise.sigma(1000.0) == pytest.approx(0.76)
    assert noise.sigma(1500.0) == pytest.approx(1.61)
    # (off-axis pixels see the plane up to 30 deg from its normal: the angle term adds up to 3 %)
    assert stds == pytest.approx([0.41, 0.76, 1.61], rel=0.05), stds


def _local_plane_std(noisy: np.ndarray, win: int = 12) -> float:
    """Median std of the z residuals of least-squares planes z = a u + b v + c over win x win windows
    (the statistic of benchmarks/bench_sensor.py, in pixel coordinates)."""
    vv, uu = np.mgrid[0:win, 0:win]
    A = np.c_[uu.ravel(), vv.ravel(), np.ones(win * win)]
    out = []
    for v0 in range(0, noisy.shape[0] - win + 1, win):
        for u0 in range(0, noisy.shape[1] - win + 1, win):
            z = noisy[v0:v0 + win, u0:u0 + win].ravel().astype(np.float64)
            if (z > 0).all():
                out.append(np.std(z - A @ np.linalg.lstsq(A, z, rcond=None)[0]))
    return float(np.median(out))


def test_preset_matches_the_real_sensor_on_a_table():
    # Residuals of local planes on a table seen at 45 deg, quantisation included, against those measured
    # on real Kinect-v1 tables (docs/DECISIONS.md): 0.90-0.99 mm at 0.8-0.9 m, 1.11-1.35 mm at 1 m,
    # 1.27-1.41 mm at 1.1 m. The previous preset gave 1.8-2.3 mm at 1 m.
    r = _renderer()
    noise = DepthNoise.preset("structured-light")
    for z, lo, hi in ((850.0, 0.85, 1.15), (1000.0, 1.0, 1.4), (1100.0, 1.1, 1.6)):
        depth, normals = _plane(r, z, tilt_deg=45.0)
        band = np.abs(depth - z) < 40  # a 80 mm wide strip of the table around z
        noisy = apply_depth_noise(depth, normals, K, noise, np.random.default_rng(3))
        s = _local_plane_std(np.where(band, noisy, 0))
        assert lo < s < hi, (z, s)
    # Quantisation: the step between distinct depth values near 1 m is 2.9 mm (real: 3 mm).
    depth, normals = _plane(r, 1000.0, tilt_deg=45.0)
    noisy = apply_depth_noise(depth, normals, K, noise, np.random.default_rng(3))
    levels = np.unique(np.round(noisy[np.abs(noisy - 1000) < 30], 3))
    assert np.median(np.diff(levels)) == pytest.approx(2.91, abs=0.05)


def test_none_is_exact():
    r = _renderer((300.0, 200.0, 100.0))
    depth, normals = _plane(r, 800.0, tilt_deg=30)
    assert (depth == 0).any() and (depth > 0).any()
    out = apply_depth_noise(depth, normals, K, DepthNoise.preset("none"), np.random.default_rng(0))
    assert out.dtype == np.float32 and np.array_equal(out, depth)


def test_edges_and_grazing_surfaces_lose_pixels():
    r = _renderer((250.0, 250.0, 100.0))
    depth, normals = _plane(r, 700.0)
    background = np.full_like(depth, 1200.0)
    scene = np.where(depth > 0, depth, background)
    n = np.where((depth > 0)[..., None], normals, np.array([0, 0, -1.0], np.float32))
    noisy = apply_depth_noise(scene, n, K, DepthNoise.preset("structured-light"), np.random.default_rng(1))
    fg = depth > 0
    edge = np.zeros_like(fg)
    edge[:, 1:] |= fg[:, 1:] != fg[:, :-1]
    edge[:, :-1] |= fg[:, 1:] != fg[:, :-1]
    edge[1:] |= fg[1:] != fg[:-1]
    edge[:-1] |= fg[1:] != fg[:-1]
    interior = ~edge
    missing_edge, missing_interior = (noisy[edge] == 0).mean(), (noisy[interior] == 0).mean()
    assert missing_edge > 0.3 and missing_interior < 0.05, (missing_edge, missing_interior)
    # The projector (to the camera's right) casts a shadow band on the background left of the box.
    cols = np.flatnonzero(fg.any(0))
    left_band = noisy[fg.any(1), cols[0] - 8: cols[0] - 2]
    assert (left_band == 0).mean() > 0.5
    # A plane seen at 86 degrees is lost; one at 30 degrees is kept.
    r = _renderer()
    for tilt, lost in ((86.0, True), (30.0, False)):
        d, nn = _plane(r, 900.0, tilt)
        out = apply_depth_noise(d, nn, K, DepthNoise.preset("structured-light"), np.random.default_rng(2))
        frac = (out[d > 0] == 0).mean()
        assert (frac > 0.9) if lost else (frac < 0.05), (tilt, frac)


def test_deterministic_and_checked():
    r = _renderer()
    depth, normals = _plane(r, 900.0, 20)
    noise = DepthNoise.preset("structured-light")
    a = apply_depth_noise(depth, normals, K, noise, np.random.default_rng(5))
    b = apply_depth_noise(depth, normals, K, noise, np.random.default_rng(5))
    assert np.array_equal(a, b)
    with pytest.raises(ConfigError, match="unknown preset 'kinect'"):
        DepthNoise.preset("kinect")
    with pytest.raises(ConfigError, match=r"normals: expected shape \(480, 640, 3\)"):
        apply_depth_noise(depth, normals[..., :2], K, noise, np.random.default_rng(0))
