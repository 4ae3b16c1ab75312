"""Depth-sensor statistics, real against synthetic: the same measurements on the real frames of
../shared/data/real and on synthetic frames of the same set-up (the real frame's K, camera distance
and elevation above its table, measured here), rendered by ``patchvote.synth.render_views`` and
passed through the noise presets.

Measured on each depth image alone (no ground truth needed, so real and synthetic are treated alike):

- ROI: the image without the border columns/rows the sensor never fills (> 90 % missing) and, for a
  synthetic frame, without the pixels where no surface was rendered (a real room has surfaces behind).
- Depth edges: on a hole-filled (nearest valid pixel), 5x5-median-filtered depth, 4-neighbours that
  differ by more than 2 % of the depth. "missing, edges" = missing fraction within 3 px of an edge.
- Grazing: normals from the filled depth (central differences 2 px apart); missing fraction where the
  angle between the normal and the viewing ray exceeds 70 deg, away (> 3 px) from edges.
- "missing, flat": missing fraction away from edges where the angle is below 60 deg.
- Quantisation step: per 100 mm depth bin, the median gap between consecutive distinct depth values
  (values held by >= 5 pixels). The real frames are stored in whole mm, so the synthetic ones are
  rounded to whole mm too (1 mm is the floor of both).
- Noise: the dominant plane (Open3D RANSAC, 10 mm) is the table; 12x12 px windows >= 95 % valid and
  inlying, facing the camera within 60 deg, get a least-squares plane z = a x + b y + c; the std of
  their z residuals, median per 100 mm depth bin.
- Edge behaviour: shadow side / lit side = missing fraction in the 4 px beside a horizontal depth step
  on the far surface, where the nearer surface lies to the right (projector shadow, the projector being
  to the camera's right) or to the left; mixed pixels = valid pixels within 1 px of an edge whose depth
  lies more than 10 mm from both the near and the far side (7x7 min / max of the filled depth).

    python benchmarks/bench_sensor.py [--images 3] [--noise structured-light] [--noise NAME:sigma0_mm=0.5,...]
                                      [--json OUT]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy import ndimage

from patchvote.bop import io
from patchvote.geometry.camera import pixel_rays
from patchvote.synth.noise import PRESETS, DepthNoise, apply_depth_noise
from patchvote.synth.scenes import SynthConfig, render_views

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
REAL = SHARED / "real"
LMO_MODELS = SHARED / "lmo" / "models"

# name, depth PNG, camera.json, models folder and objects for the synthetic twin, instances, distractors
FRAMES = [
    ("icbin 0", REAL / "icbin-cups/test/000002/depth/000000.png", REAL / "icbin-cups/camera.json",
     REAL / "icbin-cups/models", (1,), 10, 3),
    ("icbin 1", REAL / "icbin-cups/test/000002/depth/000001.png", REAL / "icbin-cups/camera.json",
     REAL / "icbin-cups/models", (1,), 10, 3),
    ("lm 6", REAL / "lm-scene6/test/000006/depth/000000.png", REAL / "lm-scene6/camera.json",
     LMO_MODELS, (1, 5, 6, 9), 1, 6),
]
DEPTH_BINS = np.arange(500.0, 1601.0, 100.0)  # bin centres, mm (+-50)
EDGE_REL = 0.02
EDGE_BAND_PX = 3
GRAZING_DEG, FLAT_DEG = 70.0, 60.0
WIN = 12


def _fill(depth: np.ndarray) -> np.ndarray:
    """Holes filled with the nearest valid pixel's depth, then a 5x5 median."""
    valid = depth > 0
    idx = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    return ndimage.median_filter(depth[tuple(idx)], size=5)


def _edges(filled: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W) bool edge pixels, and the horizontal steps: (H, W-1) bool 'nearer on the right' and
    'nearer on the left' between columns u and u + 1."""
    thr = EDGE_REL * filled
    e = np.zeros(filled.shape, bool)
    dv = np.abs(np.diff(filled, axis=0)) > np.minimum(thr[1:], thr[:-1])
    dh = np.diff(filled, axis=1)
    th = np.minimum(thr[:, 1:], thr[:, :-1])
    near_right, near_left = dh < -th, dh > th
    e[1:] |= dv
    e[:-1] |= dv
    e[:, 1:] |= near_right | near_left
    e[:, :-1] |= near_right | near_left
    return e, near_right, near_left


def _angles(filled: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) angle, deg, between the surface normal (from the filled depth) and the viewing ray."""
    h, w = filled.shape
    rays = pixel_rays(K, w, h)
    p = rays * filled[..., None]
    du = np.zeros_like(p)
    dv = np.zeros_like(p)
    du[:, 2:-2] = p[:, 4:] - p[:, :-4]
    dv[2:-2] = p[4:] - p[:-4]
    n = np.cross(du, dv)
    nn = np.linalg.norm(n, axis=-1)
    cos = np.abs((n * rays).sum(-1)) / np.maximum(nn * np.linalg.norm(rays, axis=-1), 1e-9)
    ang = np.degrees(np.arccos(np.clip(cos, 0, 1)))
    ang[nn == 0] = np.nan
    return ang


def _roi(depth: np.ndarray, surface: np.ndarray | None) -> np.ndarray:
    valid = depth > 0
    roi = np.ones(depth.shape, bool)
    cols, rows = valid.mean(0) < 0.1, valid.mean(1) < 0.1
    for line, axis in ((cols, 1), (rows, 0)):
        n = len(line)
        lo = int(np.argmax(~line)) if (~line).any() else n
        hi = int(np.argmax(~line[::-1])) if (~line).any() else n
        sl = [slice(None)] * 2
        sl[axis] = slice(0, lo)
        roi[tuple(sl)] = False
        sl[axis] = slice(n - hi, n)
        roi[tuple(sl)] = False
    if surface is not None:
        roi &= surface
    return roi


def _band(mask: np.ndarray, px: int) -> np.ndarray:
    return ndimage.binary_dilation(mask, np.ones((2 * px + 1, 2 * px + 1), bool))


def _bin_of(z: np.ndarray) -> np.ndarray:
    return np.round((z - DEPTH_BINS[0]) / 100.0).astype(int)


def quant_steps(depth: np.ndarray, roi: np.ndarray) -> dict[float, float]:
    """Depth bin centre (mm) -> median gap between consecutive distinct depth values (mm)."""
    out = {}
    z = depth[roi & (depth > 0)]
    z = np.round(z, 2)
    for c in DEPTH_BINS:
        sel = z[np.abs(z - c) <= 50]
        if len(sel) < 200:
            continue
        u, n = np.unique(sel, return_counts=True)
        u = u[n >= 5]
        if len(u) >= 4:
            out[float(c)] = float(np.median(np.diff(u)))
    return out


def plane_noise(depth: np.ndarray, K: np.ndarray, roi: np.ndarray, angles: np.ndarray) -> dict[float, float]:
    """Depth bin centre (mm) -> median std (mm) of the z residuals of local planes on the table."""
    h, w = depth.shape
    rays = pixel_rays(K, w, h)
    pts = rays * depth[..., None]
    valid = (depth > 0) & roi
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[valid][::3].astype(np.float64)))
    if len(cloud.points) < 1000:
        return {}
    o3d.utility.random.seed(0)
    model, _ = cloud.segment_plane(10.0, 3, 1000)
    a, b, c, d = model
    dist = np.abs(pts @ np.array([a, b, c], np.float32) + d)
    inlier = valid & (dist < 10.0)
    per_bin: dict[int, list[float]] = {}
    for v0 in range(0, h - WIN + 1, WIN):
        for u0 in range(0, w - WIN + 1, WIN):
            win = np.s_[v0:v0 + WIN, u0:u0 + WIN]
            ok = inlier[win]
            if ok.mean() < 0.95 or np.nanmax(angles[win]) > FLAT_DEG:
                continue
            p = pts[win][ok].astype(np.float64)
            A = np.c_[p[:, 0], p[:, 1], np.ones(len(p))]
            coef, *_ = np.linalg.lstsq(A, p[:, 2], rcond=None)
            res = p[:, 2] - A @ coef
            k = int(_bin_of(np.median(p[:, 2])))
            if 0 <= k < len(DEPTH_BINS):
                per_bin.setdefault(k, []).append(float(res.std()))
    return {float(DEPTH_BINS[k]): float(np.median(v)) for k, v in sorted(per_bin.items()) if len(v) >= 5}


def measure(depth: np.ndarray, K: np.ndarray, surface: np.ndarray | None = None) -> dict:
    """All statistics of one depth image (H, W) mm, 0 = missing. surface: (H, W) bool where a surface
    exists (synthetic frames), None for real ones."""
    roi = _roi(depth, surface)
    missing = (depth == 0) & roi
    filled = _fill(depth)
    edges, near_right, near_left = _edges(filled)
    edges &= roi
    band = _band(edges, EDGE_BAND_PX) & roi
    angles = _angles(filled, K)
    away = roi & ~band
    grazing = away & (angles > GRAZING_DEG)
    flat = away & (angles < FLAT_DEG)
    # Far side of horizontal steps: shadow side (nearer on the right: the 4 px left of column u),
    # lit side (nearer on the left: the 4 px right of column u + 1).
    shadow = np.zeros(depth.shape, bool)
    lit = np.zeros(depth.shape, bool)
    for k in range(4):
        shadow[:, : depth.shape[1] - 1 - k] |= near_right[:, k:]
        lit[:, 1 + k:] |= near_left[:, : depth.shape[1] - 1 - k]
    shadow &= roi
    lit &= roi
    near = ndimage.minimum_filter(filled, 7)
    far = ndimage.maximum_filter(filled, 7)
    ring = _band(edges, 1) & roi & (depth > 0)
    gap = far - near
    mixed = ring & (depth > near + 0.25 * gap) & (depth < far - 0.25 * gap)
    # Missing pixels none of whose 8 neighbours is missing: single-pixel dropouts.
    n_missing = ndimage.convolve(missing.astype(np.int32), np.ones((3, 3), np.int32), mode="constant")
    isolated = missing & (n_missing == 1)

    def frac(sel):
        return float(missing[sel].mean()) if sel.any() else float("nan")

    return {"missing": frac(roi), "missing_edges": frac(band), "missing_grazing": frac(grazing),
            "missing_flat": frac(flat), "grazing_px": int(grazing.sum()), "shadow_side": frac(shadow),
            "lit_side": frac(lit), "mixed": float(mixed.sum() / max(ring.sum(), 1)),
            "isolated": float(isolated.sum() / max(roi.sum(), 1)),
            "steps": quant_steps(depth, roi), "noise": plane_noise(depth, K, roi, angles)}


def real_setup(depth: np.ndarray, K: np.ndarray) -> tuple[float, float]:
    """Camera distance (mm, along the optical axis to the dominant plane) and elevation (deg, of the
    optical axis above that plane) of a real frame."""
    h, w = depth.shape
    pts = (pixel_rays(K, w, h) * depth[..., None])[depth > 0][::4].astype(np.float64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.utility.random.seed(0)
    (a, b, c, d), _ = cloud.segment_plane(8.0, 3, 1000)
    return float(abs(d / c)), float(90.0 - np.degrees(np.arccos(abs(c))))


def _merge(stats: list[dict]) -> dict:
    """Mean of the scalar statistics; per bin, the mean over the frames that have the bin."""
    out = {}
    for k in stats[0]:
        if isinstance(stats[0][k], dict):
            bins = sorted({b for s in stats for b in s[k]})
            out[k] = {b: float(np.mean([s[k][b] for s in stats if b in s[k]])) for b in bins}
        else:
            vals = [s[k] for s in stats if not np.isnan(s[k])]
            out[k] = float(np.mean(vals)) if vals else float("nan")
    return out


def synthetic(models: Path, objects: tuple[int, ...], instances: int, distractors: int, camera: Path,
              distance: float, elevation: float, images: int, noises: dict[str, DepthNoise]) -> dict[str, dict]:
    """The statistics of ``images`` synthetic views of the set-up, per noise model."""
    cfg = SynthConfig(scenes=images, images=1, objects=objects, instances=instances, distractors=distractors,
                      camera=str(camera), distance_mm=(distance - 30, distance + 30),
                      elevation_deg=(elevation - 3, min(elevation + 3, 90.0)), table_mm=(700.0, 900.0), seed=11)
    per: dict[str, list] = {n: [] for n in noises}
    for view in render_views(models, cfg):
        for name, noise in noises.items():
            rng = np.random.default_rng([11, view.scene_id])
            d = apply_depth_noise(view.depth, view.normals, view.K, noise, rng)
            d = np.round(d)  # whole mm, as the real frames are stored
            per[name].append(measure(d, view.K, view.depth > 0))
    return {n: _merge(v) for n, v in per.items()}


def _fmt(x: float | None, pct: bool = True) -> str:
    if x is None or np.isnan(x):
        return "–"
    return f"{100 * x:.1f} %" if pct else f"{x:.2f}"


def missing_table(rows: list[tuple[str, dict]]) -> str:
    """Markdown: missing pixels and edge behaviour, one row per frame (or per synthetic noise model)."""
    lines = ["| frame | missing | ±3 px of edges | grazing > 70° | flat < 60° | single-pixel holes | shadow side | "
             "lit side | mixed px |", "|---|---|---|---|---|---|---|---|---|"]
    for name, s in rows:
        lines.append(f"| {name} | {_fmt(s['missing'])} | {_fmt(s['missing_edges'])} | {_fmt(s['missing_grazing'])} | "
                     f"{_fmt(s['missing_flat'])} | {_fmt(s['isolated'])} | {_fmt(s['shadow_side'])} | "
                     f"{_fmt(s['lit_side'])} | {_fmt(s['mixed'])} |")
    return "\n".join(lines)


def depth_table(rows: list[tuple[str, dict]], key: str) -> str:
    """Markdown: a per-depth statistic ('steps' or 'noise', mm), one row per frame."""
    bins = sorted({b for _, s in rows for b in s[key]})
    lines = ["| frame | " + " | ".join(f"{b / 1000:.1f} m" for b in bins) + " |", "|---|" + "---|" * len(bins)]
    for name, s in rows:
        lines.append(f"| {name} | " + " | ".join(_fmt(s[key].get(b), False) for b in bins) + " |")
    return "\n".join(lines)


def parse_noise(spec: str) -> tuple[str, DepthNoise]:
    """'structured-light' or 'NAME:field=value,field=value' (fields replaced in structured-light)."""
    if ":" not in spec:
        return spec, DepthNoise.preset(spec)
    name, _, fields = spec.partition(":")
    kw = {}
    for item in fields.split(","):
        k, _, v = item.partition("=")
        kw[k] = type(getattr(PRESETS["structured-light"], k))(float(v) if v not in ("True", "False") else v == "True")
    return name, dataclasses.replace(PRESETS["structured-light"], **kw)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--images", type=int, default=3, help="synthetic views per real frame (default 3)")
    p.add_argument("--noise", action="append", default=None,
                   help="noise model: a preset name or NAME:field=value,... (repeatable; default structured-light)")
    p.add_argument("--json", type=Path, help="write every number here")
    a = p.parse_args()
    if not REAL.is_dir():
        sys.exit(f"needs the real frames at {REAL}")
    noises = dict(parse_noise(x) for x in (a.noise or ["structured-light"]))
    rows, record = [], {}
    for name, depth_png, camera_json, models, objects, inst, distr in FRAMES:
        cam = io.load_camera(camera_json)
        depth = io.load_depth(depth_png, cam.depth_scale, (cam.height, cam.width))
        dist, elev = real_setup(depth, cam.K)
        real = measure(depth, cam.K)
        rows.append((f"{name} real ({dist:.0f} mm, {elev:.0f}°)", real))
        record[name] = {"distance_mm": dist, "elevation_deg": elev, "real": real}
        if not models.is_dir():
            print(f"{name}: models {models} not found; no synthetic twin", file=sys.stderr)
            continue
        syn = synthetic(models, objects, inst, distr, camera_json, dist, elev, a.images, noises)
        for n, st in syn.items():
            rows.append((f"{name} synthetic, {n}", st))
            record[name][n] = st
    print(missing_table(rows), "\n\nQuantisation step, mm (median gap between distinct depth values)\n")
    print(depth_table(rows, "steps"), "\n\nNoise, mm (std of local-plane residuals on the table)\n")
    print(depth_table(rows, "noise"))
    if a.json:
        a.json.write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
