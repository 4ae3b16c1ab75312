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
    r, noise, stds = _renderer(), DepthNoise.preset("structured-light"), []
    for z in (500.0, 1000.0, 1500.0):
        depth, normals = _plane(r, z)
        assert np.allclose(depth, z, atol=1e-3)
        noisy = apply_depth_noise(depth, normals, K, noise, np.random.default_rng(0))
        valid = noisy > 0
        assert valid.mean() > 0.97
        assert abs(np.mean(noisy[valid]) - z) < 0.2 + 1e-3 * z
        stds.append(np.std(noisy[valid]))
    assert 0.8 < stds[0] < 1.3, stds
    assert 3.5 < stds[2] < 5.0, stds
    assert stds[0] < stds[1] < stds[2]
    assert noise.sigma(500.0) == pytest.approx(0.925) and noise.sigma(1500.0) == pytest.approx(3.925)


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
