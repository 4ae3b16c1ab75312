"""Pictures for looking rather than reading: pose overlays of any method's BOP results, and the votes
of one object.

Overlays (:func:`show_results`): each estimated model's silhouette, rendered at the estimated pose, is
outlined over the frame's RGB image (or its depth, colour-mapped, when the dataset has no RGB) -- green
when the estimate is correct (ADD(-S) < ``add_th`` · d against a ground-truth instance of the same
object, matched greedily by decreasing score as :func:`patchvote.metrics.match_greedy`), red when it is
not, yellow when the image has no ground truth. Ground-truth silhouettes are outlined thinly in white.
A legend lists, per estimate, its number (also written beside its contour), object id, score and
ADD(-S)/d to the nearest ground truth of its object. Without ground truth (``no_gt``, or an image that
has none) the legend gives instead the one check the depth allows: the median distance, along the rays,
between the observed depth and the posed model's surface over its silhouette (:class:`SurfaceCheck`), mm.

Vote pictures (:func:`vote_picture`): the translations of every patch's pose vote, coloured by
cluster, over the segment's points, seen orthographically from the camera, from above and from the
side; and, when the true pose is known, each vote's rotation error against its translation error with
the ICP basin (15 deg, 0.1 · d) drawn as a box.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from patchvote.bop.dataset import BopDataset, Frame
from patchvote.bop.io import atomic_write, save_json, save_rgb
from patchvote.bop.results import ResultRow, read_results
from patchvote.errors import ConfigError, EstimationError
from patchvote.geometry.mesh import Mesh
from patchvote.metrics import check_rows, match_greedy
from patchvote.pose_error import add_or_adi
from patchvote.synth.render import Renderer

__all__ = ["colormap_depth", "PoseVerdict", "judge", "overlay", "mask_overlay", "show_results", "SurfaceCheck", "VotePicture",
           "vote_picture", "BASIN_DEG", "BASIN_D"]

# Colours, RGB.
CORRECT, WRONG, UNKNOWN, GT = (40, 220, 40), (235, 40, 40), (250, 210, 0), (235, 235, 235)
# Distinct colours for the masks of one image (matplotlib's tab10), RGB.
PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75), (227, 119, 194),
           (127, 127, 127), (188, 189, 34), (23, 190, 207))
BASIN_DEG, BASIN_D = 15.0, 0.1  # the ICP basin: rotation error deg, translation error / d


def colormap_depth(depth: np.ndarray) -> np.ndarray:
    """Depth (H, W) mm, 0 = missing -> (H, W, 3) uint8 RGB, turbo colour map over the 1st-99th
    percentile of the valid depths, black where missing."""
    valid = depth > 0
    if not valid.any():
        return np.zeros(depth.shape + (3,), np.uint8)
    lo, hi = np.percentile(depth[valid], [1, 99])
    scaled = np.clip((depth - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    img = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    img[~valid] = 0
    return img


# ------------------------------------------------------------------------------------------- overlays
@dataclass(frozen=True)
class PoseVerdict:
    """One estimate judged against the ground truth. error: ADD(-S) / d to the matched ground truth
    (correct) or to the nearest one of the same object (wrong), None when there is none; gt_id: the
    matched ground-truth index in the image, None when unmatched; correct: None when the image has
    no ground truth."""

    obj_id: int
    score: float
    error: float | None
    gt_id: int | None
    correct: bool | None


def judge(rows: list[ResultRow], frame: Frame | None, models: dict, symmetric: dict[int, bool],
          diameters: dict[int, float], add_th: float = 0.1) -> list[PoseVerdict]:
    """Judge one image's estimates. Args: rows of one image; frame: its ground truth (None: the image
    is not annotated); models: obj_id -> Mesh (its vertices are the ADD points); symmetric, diameters
    (mm) per obj_id; add_th: correct below add_th · d. Returns: one verdict per row, in row order."""
    out: list[PoseVerdict | None] = [None] * len(rows)
    if frame is None:
        return [PoseVerdict(r.obj_id, r.score, None, None, None) for r in rows]
    for obj_id in sorted({r.obj_id for r in rows}):
        idx = [i for i, r in enumerate(rows) if r.obj_id == obj_id]
        insts = [x for x in frame.instances if x.obj_id == obj_id]
        pts, d = models[obj_id].vertices, diameters[obj_id]
        errors = np.array([[add_or_adi(rows[i].R, rows[i].t, x.T_m2c[:3, :3], x.T_m2c[:3, 3], pts, symmetric[obj_id]) / d
                            for x in insts] for i in idx]).reshape(len(idx), len(insts))
        match = match_greedy(errors, np.array([rows[i].score for i in idx]), add_th)
        for j, i in enumerate(idx):
            if match[j] >= 0:
                out[i] = PoseVerdict(obj_id, rows[i].score, float(errors[j, match[j]]), insts[match[j]].gt_id, True)
            else:
                out[i] = PoseVerdict(obj_id, rows[i].score, float(errors[j].min()) if len(insts) else None, None, False)
    return out


class SurfaceCheck:
    """How well posed models lie on the observed depth, without ground truth: over the model's silhouette
    at the pose, the observed depth against the model's own rendered depth (its camera-facing surface),
    pixel by pixel along the rays. Occluded parts count as disagreeing (the median tolerates up to half
    of them). Distances to the nearest model point would not do: a model slid along the table still has
    its base on the observed table. Args: meshes obj_id -> Mesh (mm); renderer keyed by obj_id (None:
    built from meshes)."""

    def __init__(self, meshes: dict[int, Mesh], renderer: Renderer | None = None):
        self.renderer = renderer or Renderer(meshes)

    def distances(self, depth: np.ndarray, K: np.ndarray, obj_id: int, T_m2c: np.ndarray) -> np.ndarray:
        """(N,) mm: |observed depth - model depth| at the N pixels of the silhouette with a valid depth."""
        h, w = depth.shape
        model = self.renderer.render(K, w, h, [(obj_id, np.asarray(T_m2c, float))]).depth
        sel = (model > 0) & (depth > 0) & np.isfinite(depth)
        return np.abs(depth[sel] - model[sel]).astype(np.float64)

    def median(self, depth: np.ndarray, K: np.ndarray, obj_id: int, T_m2c: np.ndarray) -> float | None:
        """The median of :meth:`distances`, mm; None when no observed point lies in the silhouette."""
        d = self.distances(depth, K, obj_id, T_m2c)
        return float(np.median(d)) if len(d) else None


def _contours(mask: np.ndarray) -> list[np.ndarray]:
    found, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return list(found)


def overlay(image: np.ndarray, K: np.ndarray, renderer: Renderer, rows: list[ResultRow], verdicts: list[PoseVerdict],
            gt: list[tuple[int, np.ndarray]] = (), legend: int = 12, surface: list[float | None] | None = None) -> np.ndarray:
    """Draw the estimates' and ground truths' silhouette contours over an image.

    Args: image (H, W, 3) uint8 RGB; K (3, 3); renderer keyed by obj_id; rows and their verdicts;
    gt: (obj_id, T_m2c (4, 4) mm) of the ground-truth instances; legend: at most this many legend
    lines (the rest are counted); surface: per row, the median depth-to-model distance (SurfaceCheck), mm, shown
    for the rows without ground truth. Returns: (H', W, 3) uint8 RGB, the image with a legend band below.
    """
    h, w = image.shape[:2]
    img = np.ascontiguousarray(image.copy())
    thick = max(1, round(w / 320))
    for obj_id, T in gt:
        cv2.drawContours(img, _contours(renderer.silhouette(obj_id, T, K, w, h)), -1, GT, 1, cv2.LINE_AA)
    lines = []
    for n, (r, v) in enumerate(zip(rows, verdicts), start=1):
        colour = UNKNOWN if v.correct is None else (CORRECT if v.correct else WRONG)
        found = _contours(renderer.silhouette(r.obj_id, r.T_m2c, K, w, h))
        cv2.drawContours(img, found, -1, colour, thick + 1, cv2.LINE_AA)
        if found:
            x, y, _, _ = cv2.boundingRect(np.vstack(found))
            _text(img, str(n), (x, max(y - 4, 12)), colour)
        err = "no GT" if v.error is None else f"ADD(-S)/d {v.error:.3f}"
        if v.correct is None and surface is not None and surface[n - 1] is not None:
            err = f"depth-to-model {surface[n - 1]:.1f} mm (no GT)"
        verdict = "" if v.correct is None else ("  correct" if v.correct else "  wrong")
        lines.append((f"{n}: obj {r.obj_id}  score {r.score:.3f}  {err}{verdict}", colour))
    if not lines:
        lines = [("no estimate", GT)]
    if len(lines) > legend:
        lines = lines[: legend - 1] + [(f"... and {len(lines) - legend + 1} more", GT)]
    row_h = 18
    band = np.full((row_h * len(lines) + 8, w, 3), 24, np.uint8)
    for i, (text, colour) in enumerate(lines):
        _text(band, text, (6, row_h * (i + 1)), colour, outline=False)
    return np.vstack([img, band])


def mask_overlay(image: np.ndarray, masks: list[tuple[str, np.ndarray]], alpha: float = 0.45) -> np.ndarray:
    """Draw masks over an image: each (label, mask (H, W) bool) filled translucent (``alpha``) in its
    own colour, outlined, labelled at its top-left. Args: image (H, W, 3) uint8 RGB.
    Returns: (H, W, 3) uint8 RGB."""
    img = np.ascontiguousarray(image.copy())
    for i, (label, mask) in enumerate(masks):
        colour = PALETTE[i % len(PALETTE)]
        img[mask] = ((1 - alpha) * img[mask] + alpha * np.array(colour)).astype(np.uint8)
        found = _contours(mask)
        cv2.drawContours(img, found, -1, colour, 2, cv2.LINE_AA)
        if found:
            x, y, _, _ = cv2.boundingRect(np.vstack(found))
            _text(img, label, (x, max(y - 4, 12)), colour)
    return img


def _text(img: np.ndarray, text: str, at: tuple[int, int], colour: tuple[int, int, int], outline: bool = True) -> None:
    if outline:  # a dark rim keeps the text readable over any image
        cv2.putText(img, text, at, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, at, cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)


def show_results(dataset_dir: str | Path, results: str | Path, out_dir: str | Path, split: str = "test",
                 images: int | None = None, models_dir: str = "models", add_th: float = 0.1,
                 progress: bool = True, no_gt: bool = False, rerun: str | Path | None = None) -> Path:
    """Write one overlay PNG per image with results and an ``index.json`` describing them; with ``rerun``,
    also a Rerun recording of the same images in 3D (patchvote.rerun_log: the depth's points, each
    model at its estimated pose coloured by score, the ground truths, the overlays).

    Args: dataset_dir: a BOP dataset; results: a BOP results CSV of any method; out_dir: created if
    needed; split; images: only the first N images with results (scene, image order); models_dir: the
    dataset's models folder to render and score with; add_th: correctness threshold, · d; no_gt: ignore
    any ground truth (as for a dataset without it: every pose yellow, with its depth-to-model distance).
    Returns: the path of index.json: ``{"dataset", "results", "split", "add_th", "rerun" (the recording's
    path relative to out_dir, or None), "images": [{"scene_id",
    "im_id", "png" (relative to out_dir), "source" ("rgb" | "depth" | "none"), "annotated", "poses":
    [{"obj_id", "score", "add_over_d", "gt_id", "correct", "surface_mm"}]}], "counts": {"poses", "correct",
    "wrong", "unknown"}}``; surface_mm: the median distance between the observed depth and the model's
    surface over its silhouette (:class:`SurfaceCheck`), for the poses without ground truth, else None.
    Raises: BopFormatError when the results name objects, scenes or images the dataset does not have,
    or dataset files are malformed; ConfigError for images < 1.
    """
    if images is not None and images < 1:
        raise ConfigError(f"--images: expected at least 1, got {images}")
    results, out = Path(results), Path(out_dir)
    dataset = BopDataset(dataset_dir, split, models_dir=models_dir)
    rows = read_results(results, check_name=False)
    infos = dataset.models_info
    grouped = check_rows(dataset, rows, set(infos), results)
    by_image: dict[tuple[int, int], list[ResultRow]] = {}
    for (scene_id, im_id, _), rs in sorted(grouped.items()):
        by_image.setdefault((scene_id, im_id), []).extend(rs)
    keys = sorted(by_image)[:images]
    obj_ids = sorted({r.obj_id for k in keys for r in by_image[k]})
    meshes = {o: dataset.model(o) for o in obj_ids}
    gt_objs: set[int] = set()
    scenes: dict[int, tuple] = {}  # scene -> (cameras, ground truths or None when not annotated, gt infos)
    for scene_id in sorted({s for s, _ in keys}):
        annotated = not no_gt and (dataset.scene_dir(scene_id) / "scene_gt.json").exists()
        gts = dataset.scene_gt(scene_id) if annotated else None
        scenes[scene_id] = (dataset.scene_camera(scene_id), gts, dataset.scene_gt_info(scene_id) if annotated else {})
        gt_objs |= {g.obj_id for im in (gts or {}).values() for g in im if g.obj_id in infos}
    for o in sorted(gt_objs - set(meshes)):
        meshes[o] = dataset.model(o)
    renderer = Renderer(meshes)
    checker = None
    symmetric = {o: infos[o].symmetric for o in meshes}
    diameters = {o: infos[o].diameter for o in meshes}
    out.mkdir(parents=True, exist_ok=True)
    recording = None
    if rerun is not None:
        from patchvote.rerun_log import SceneFrame, SceneRecording

        recording = SceneRecording(rerun, meshes)
    entries, counts = [], {"poses": 0, "correct": 0, "wrong": 0, "unknown": 0}
    for n, (scene_id, im_id) in enumerate(tqdm(keys, desc="show", unit="image", disable=not progress)):
        rows_i = sorted(by_image[(scene_id, im_id)], key=lambda r: -r.score)
        cams, gts, gt_infos = scenes[scene_id]
        has_gt = gts is not None and im_id in gts
        frame = dataset.frame(scene_id, im_id, cams[im_id], gts[im_id] if has_gt else [],
                              gt_infos.get(im_id) if has_gt else None, load_masks=False)
        if frame.rgb is not None:
            image, source = frame.rgb, "rgb"
        elif frame.depth is not None:
            image, source = colormap_depth(frame.depth), "depth"
        else:
            image, source = np.zeros((dataset.camera.height, dataset.camera.width, 3), np.uint8), "none"
        verdicts = judge(rows_i, frame if has_gt else None, meshes, symmetric, diameters, add_th)
        gt = [(x.obj_id, x.T_m2c) for x in frame.instances if x.obj_id in meshes]
        surface: list[float | None] = [None] * len(rows_i)
        if not has_gt and frame.depth is not None:
            checker = checker or SurfaceCheck(meshes, renderer)
            surface = [checker.median(frame.depth, frame.K, r.obj_id, r.T_m2c) for r in rows_i]
        name = f"{scene_id:06d}_{im_id:06d}.png"
        picture = overlay(image, frame.K, renderer, rows_i, verdicts, gt, surface=surface)
        save_rgb(out / name, picture)
        if recording is not None:
            recording.log(SceneFrame(n, None, frame.K, frame.depth, frame.rgb,
                                     [(r.obj_id, r.score, r.T_m2c) for r in rows_i], gt, picture))
        poses = [{"obj_id": v.obj_id, "score": v.score, "add_over_d": v.error, "gt_id": v.gt_id, "correct": v.correct,
                  "surface_mm": sm} for v, sm in zip(verdicts, surface)]
        for v in verdicts:
            counts["poses"] += 1
            counts["unknown" if v.correct is None else ("correct" if v.correct else "wrong")] += 1
        entries.append({"scene_id": scene_id, "im_id": im_id, "png": name, "source": source, "annotated": has_gt,
                        "poses": poses})
    rel = None
    if recording is not None:
        path = recording.close()
        rel = os.path.relpath(path.resolve(), out.resolve())
    index = out / "index.json"
    save_json(index, {"dataset": str(dataset.root), "results": str(results), "split": split, "add_th": add_th,
                      "rerun": rel, "images": entries, "counts": counts})
    return index


# ---------------------------------------------------------------------------------------- vote picture
@dataclass(frozen=True)
class VotePicture:
    """What :func:`vote_picture` drew. png: its path; votes: their number (each patch's voting
    hypotheses); clusters: supports (summed vote weights) of the clusters, largest first; estimate:
    T_m2c (4, 4) of the full pipeline, None when no frame was given; in_basin: weighted fraction of
    votes within the ICP basin of the truth, None without it."""

    png: Path
    votes: int
    clusters: tuple[float, ...]
    estimate: np.ndarray | None
    in_basin: float | None


def vote_picture(estimator, obj_id: int, cloud: np.ndarray, out_png: str | Path, T_true: np.ndarray | None = None,
                 frame=None, coloured: int = 6) -> VotePicture:
    """Draw the pose votes of one object's segment.

    Args: estimator: a :class:`patchvote.estimate.PatchVoteEstimator` knowing obj_id; cloud (N, 3) mm, camera
    frame: the object's segment; out_png: the PNG to write; T_true (4, 4) mm: the true pose, to mark and
    to measure each vote's error against; frame: a :class:`patchvote.estimate.FrameContext` (depth, K)
    to run the whole pipeline and mark its final estimate; coloured: the largest clusters drawn in
    distinct colours, the others grey.
    Returns: VotePicture. Raises: EstimationError when the cloud yields no vote.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from patchvote.train.loop import vote_errors
    from patchvote.voting import cluster_votes

    o = estimator.objects[obj_id]
    d = o.info.diameter
    cloud = np.asarray(cloud, dtype=np.float64)
    _, P, weights = estimator.vote(obj_id, cloud)
    if len(P) == 0:
        raise EstimationError(f"object {obj_id}: no usable patch in the {len(cloud)}-point cloud, no vote to draw")
    clusters = cluster_votes(P, d, estimator.config.cluster, np.random.default_rng(estimator.config.seed), weights)
    label = np.full(len(P), -1)
    for j, cl in reversed(list(enumerate(clusters[:coloured]))):  # a vote in several clusters: the largest's
        label[cl.members] = j
    estimate = None
    if frame is not None:
        found = estimator.estimate_object(obj_id, cloud, 1, frame)
        estimate = found[0].T_m2c if found else None
    palette = plt.get_cmap("tab10").colors
    colours = np.array([palette[j % 10] if j >= 0 else (0.62, 0.62, 0.62) for j in label])
    t = P[:, :3, 3]
    rng = np.random.default_rng(0)
    bg = cloud[rng.choice(len(cloud), min(len(cloud), 3000), replace=False)]
    centre = cloud.mean(axis=0)
    half = 1.2 * d
    inside = np.all(np.abs(t - centre) <= half, axis=1)

    with_errors = T_true is not None
    fig, axes = plt.subplots(1, 4 if with_errors else 3, figsize=(19 if with_errors else 14.5, 4.9))
    views = (("camera view (x right, y down)", 0, 1, True), ("top view (x, depth z)", 0, 2, False),
             ("side view (depth z, y down)", 2, 1, True))
    for ax, (title, a, b, flip) in zip(axes, views):
        ax.scatter(bg[:, a], bg[:, b], s=2, c="#c8d0da", linewidths=0, label="segment")
        order = np.argsort(label >= 0)  # grey first, coloured on top
        ax.scatter(t[order, a], t[order, b], s=9, c=colours[order], linewidths=0)
        for j, cl in enumerate(clusters[:coloured]):
            c = cl.T_m2c[:3, 3]
            ax.scatter(c[a], c[b], s=90, marker="P", color=palette[j % 10], edgecolors="k", linewidths=0.8,
                       label=f"cluster {j + 1}: {cl.support:.0f} votes" if a == 0 and b == 1 else None)
        if estimate is not None:
            ax.scatter(estimate[a, 3], estimate[b, 3], s=260, marker="*", color="gold", edgecolors="k", linewidths=1,
                       label="estimate (after ICP)")
        if T_true is not None:  # on top: a cross on the star when the estimate is right
            ax.scatter(T_true[a, 3], T_true[b, 3], s=110, marker="x", color="k", linewidths=2, label="truth")
        ax.set_xlim(centre[a] - half, centre[a] + half)
        ax.set_ylim(centre[b] + half, centre[b] - half) if flip else ax.set_ylim(centre[b] - half, centre[b] + half)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("xyz"[a] + " mm")
        ax.set_ylabel("xyz"[b] + " mm")
    axes[0].legend(loc="lower left", fontsize=7, framealpha=0.8)
    in_basin = None
    if with_errors:
        rot, trans = vote_errors(P, np.asarray(T_true, dtype=np.float64), o.model.symmetries)
        rel = trans / d
        basin = (rot < BASIN_DEG) & (rel < BASIN_D)
        in_basin = float(np.average(basin, weights=weights))
        ax = axes[3]
        ax.scatter(np.maximum(rel, 1e-3), np.maximum(rot, 0.1), s=9, c=colours, linewidths=0)
        ax.add_patch(Rectangle((1e-3, 0.1), BASIN_D - 1e-3, BASIN_DEG - 0.1, fill=False, ec="k", lw=1.5, ls="--"))
        ax.text(1.2e-3, BASIN_DEG * 1.15, f"ICP basin: {100 * in_basin:.0f}% of votes", fontsize=8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlim(1e-3, max(3.0, rel.max() * 1.2))
        ax.set_ylim(0.1, 200)
        ax.set_xlabel("translation error / d")
        ax.set_ylabel("rotation error, degrees")
        ax.set_title("every vote against the truth", fontsize=10)
    fig.suptitle(f"object {obj_id}: {len(P)} votes from {len(cloud)} points, {len(clusters)} clusters "
                 f"({int((~inside).sum())} votes outside the view)", fontsize=11)
    fig.tight_layout()
    out_png = Path(out_png)
    atomic_write(out_png, lambda tmp: fig.savefig(tmp, format="png", dpi=90))
    plt.close(fig)
    return VotePicture(out_png, len(P), tuple(cl.support for cl in clusters), estimate, in_basin)
