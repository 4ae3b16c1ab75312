"""Real sensor frames (../shared/data/real, skipped when absent): the plane source on IC-BIN's bin of
cups, and poses whose models lie on the observed depth (no ground truth: the depth is the judge)."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from patchvote.bop import io
from patchvote.segment.plane import segment_plane
from patchvote.segment.sources import PlaneMasks
from patchvote.show import SurfaceCheck

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "icbin-cups"
CUP_D = 136.616  # models_info.json
BIN_BOX = np.s_[115:405, 165:470]  # the bin in frame 0 (rows, columns), read off its RGB image


@pytest.fixture(scope="module")
def icbin() -> Path:
    if not (REAL / "test" / "000002" / "depth" / "000000.png").exists():
        pytest.skip("real IC-BIN frames (../shared/data/real/icbin-cups) not present")
    return REAL


def _frame(root: Path, im: int):
    cam = io.load_camera(root / "camera.json")
    return cam, io.load_depth(root / "test" / "000002" / "depth" / f"{im:06d}.png", cam.depth_scale, (cam.height, cam.width))


def test_plane_source_finds_the_bins_contents(icbin):
    cam, depth = _frame(icbin, 0)
    seg = segment_plane(depth, cam.K, CUP_D)
    # The support is the table under the bin: the camera 846 mm above it (measured), half the points on it.
    assert 830 < seg.plane[3] < 860 and seg.plane_fraction > 0.4
    box = np.zeros(depth.shape, bool)
    box[BIN_BOX] = True
    fg = np.logical_or.reduce(seg.components)
    high = box & (np.nan_to_num(seg.height, nan=-1.0) > 20.0)  # the bin's contents, 2 cm above the table
    assert (fg & high).sum() > 0.95 * high.sum()  # measured 99 %
    assert (fg & box).sum() > 0.85 * fg.sum()  # measured 88 % (the rest: cables, the wall's foot)
    assert all((c & box).sum() > 0.95 * c.sum() for c in seg.components[:4])  # the largest ones are in the bin
    # Seen obliquely (frame 1) the bin's walls are planes standing on the table: left out.
    cam, depth = _frame(icbin, 1)
    seg = segment_plane(depth, cam.K, CUP_D)
    assert seg.walls.sum() > 10000 and not (np.logical_or.reduce(seg.components) & seg.walls).any()


def test_poses_lie_on_the_observed_depth_ppf(icbin):
    # A method needing no training (the PPF baseline) on the plane's components: the two best poses'
    # models lie on the observed depth (median depth-to-model distance, SurfaceCheck: measured 1.7 and 5.2 mm).
    from patchvote.baselines.ppf import PPFEstimator
    from patchvote.runner import estimate_depth

    cam, depth = _frame(icbin, 0)
    estimator = PPFEstimator.from_models(icbin / "models", [1])
    found, skips = estimate_depth(estimator, depth, cam.K, {1: 2}, PlaneMasks({1: CUP_D}, whole=False))
    assert len(found) == 2 and found[0].score >= found[1].score
    check = SurfaceCheck({1: io.load_model(icbin / "models" / "obj_000001.ply")})
    medians = [check.median(depth, cam.K, 1, e.T_m2c) for e in found]
    assert medians[0] < 2.5 and max(medians) < 7.0, medians


@pytest.fixture(scope="module")
def cup_checkpoints(icbin, tmp_path_factory) -> Path:
    """The cup's 3DPVNet: PATCHVOTE_CUP_CHECKPOINTS when set, else trained here (the fast
    preset's 60 epochs: about an hour in float32, at the minute an epoch of docs/REAL.md)."""
    if os.environ.get("PATCHVOTE_CUP_CHECKPOINTS"):
        return Path(os.environ["PATCHVOTE_CUP_CHECKPOINTS"])
    from patchvote.cli import main

    out = tmp_path_factory.mktemp("cup")
    assert main(["train", "--models", str(icbin / "models"), "--obj-id", "1", "--out", str(out), "--quiet"]) == 0
    return out


@pytest.mark.slow
def test_estimate_frame_plane_poses_lie_on_the_depth(icbin, cup_checkpoints, tmp_path):
    from patchvote.cli import main

    out = tmp_path / "poses.json"
    assert main(["estimate-frame", "--depth", str(icbin / "test/000002/depth/000000.png"), "--camera",
                 str(icbin / "camera.json"), "--checkpoints", str(cup_checkpoints), "--masks", "plane", "--obj", "1",
                 "--instances", "12", "--plane-targets", "components", "--out", str(out)]) == 0
    poses = json.loads(out.read_text())["poses"]
    assert len(poses) >= 8
    cam, depth = _frame(icbin, 0)
    check = SurfaceCheck({1: io.load_model(icbin / "models" / "obj_000001.ply")})
    medians = sorted(check.median(depth, cam.K, 1, np.r_[np.c_[np.reshape(p["cam_R_m2c"], (3, 3)), p["cam_t_m2c"]],
                                                         [[0, 0, 0, 1]]]) for p in poses)
    # The best instances lie on the depth: at least three poses within 3 mm (median point-to-surface),
    # the cups docs/REAL.md finds on the depth of this frame (the next pose, 3.0-3.3 mm off on the
    # networks measured, lies on the room at the image's top edge).
    assert medians[2] < 3.0, medians
