"""Objectness: does a patch belong to the object? A small head on the network's fused patch features
(``PatchVoteNet.fused``, what PV regresses the pose from), trained after the network, which stays
frozen, on rendered scenes: the object among clutter shapes (the synthetic scenes' random boxes and
cylinders, and random convex blobs) before a plane, with the training's sensor noise. The renderer
knows which point is whose, so each patch's label comes free: its centre on the object or not.

At estimation (``votes.objectness``) each patch's votes are weighted by its objectness: in a whole
scene (``--masks none``) the clutter's votes no longer outweigh the object's. The head is saved beside
the network as ``objectness.safetensors``, with the SHA-256 of the weights it was trained on.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from torch import nn
from tqdm import tqdm

from patchvote import metrics
from patchvote.bop.io import atomic_write, read_safetensors
from patchvote.errors import CheckpointError, ConfigError
from patchvote.geometry.camera import depth_to_cloud
from patchvote.geometry.mesh import Mesh, load_mesh
from patchvote.geometry.se3 import make_T
from patchvote.model.net import PatchVoteNet
from patchvote.patches import Patches, cut_patches
from patchvote.synth.noise import DepthNoise, apply_depth_noise
from patchvote.synth.render import Renderer
from patchvote.synth.scenes import distractor_shapes
from patchvote.train.checkpoint import file_sha256, load_checkpoint
from patchvote.train.data import IMAGE_SIZE, LM_K, random_pose

__all__ = ["ObjectnessHead", "clutter_shapes", "scene_patches", "train_objectness", "load_objectness", "trained_head", "FILE"]

FILE = "objectness.safetensors"
HIDDEN = 64            # the head's hidden width
BLOBS = 12             # random convex blobs among the clutter shapes
CLUTTER = (2, 6)       # clutter shapes per rendered scene (at least, at most)
SCENE_PATCHES = 4      # patches cut from a rendered scene, x m
HELD_OUT = 8           # rendered scenes the head is checked on (AUROC), not trained on
PLANE_LEFT = 0.7       # the plane's points kept within this x D of the object (what a support plane's removal leaves)
SCENES = 1000          # the default training: this many rendered scenes, the same head on any machine


class ObjectnessHead(nn.Module):
    """fused (B, F) -> objectness logits (B,)."""

    def __init__(self, dim: int, hidden: int = HIDDEN):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, fused: torch.Tensor) -> torch.Tensor:
        return self.mlp(fused)[:, 0]


def clutter_shapes(rng: np.random.Generator) -> list[Mesh]:
    """The synthetic scenes' distractor shapes and BLOBS random convex blobs (hulls of 12 random points,
    40-160 mm), mm."""
    shapes = list(distractor_shapes(rng).values())
    for _ in range(BLOBS):
        hull = trimesh.convex.convex_hull(rng.normal(size=(12, 3)) * rng.uniform(20, 80, 3))
        shapes.append(Mesh(np.array(hull.vertices), np.array(hull.faces, dtype=np.int64), np.array(hull.vertex_normals)))
    return shapes


def _plane() -> Mesh:
    tm = trimesh.creation.box((3000.0, 3000.0, 10.0))
    return Mesh(np.array(tm.vertices), np.array(tm.faces, dtype=np.int64), np.array(tm.vertex_normals))


def scene_patches(renderer: Renderer, n_shapes: int, diameter: float, cfg, m: int,
                  rng: np.random.Generator) -> tuple[Patches, np.ndarray] | None:
    """One rendered scene of ``renderer``'s object (key 0) at a random pose, CLUTTER shapes (keys 1 to
    ``n_shapes``) around it within 1.5 D sideways and 0.6 D in depth, and a plane (key 'plane') 0.5-1 D
    behind it, tilted up to 60 degrees, kept only within PLANE_LEFT x D of the object; depth noise of
    ``cfg.data.noise``. Returns: its patches (cut as a whole scene is, SCENE_PATCHES x ``m``) and their
    labels (P,) bool, True for a patch whose centre lies on the object; None for a scene of too few
    points, or whose patches are all of one label."""
    T = random_pose(rng, cfg.data.distance_mm)
    c = T[:3, 3]
    instances = [(0, T)]
    for key in rng.choice(np.arange(1, n_shapes + 1), rng.integers(*CLUTTER, endpoint=True), replace=False):
        offset = np.r_[rng.uniform(-1.5, 1.5, 2), rng.uniform(-0.6, 0.6)] * diameter
        instances.append((int(key), make_T(Rotation.random(random_state=rng).as_matrix(), c + offset)))
    tilt = Rotation.from_rotvec(rng.normal(size=3) * np.radians(60) / np.sqrt(3)).as_matrix()
    instances.append(("plane", make_T(tilt, c * (1 + rng.uniform(0.5, 1.0) * diameter / np.linalg.norm(c)))))
    rend = renderer.render(LM_K, *IMAGE_SIZE, instances)
    depth = apply_depth_noise(rend.depth, rend.normals, LM_K, DepthNoise.preset(cfg.data.noise), rng)
    points, pixels = depth_to_cloud(depth, LM_K)
    seen = rend.visible[pixels[:, 1], pixels[:, 0]]
    # The plane as a support plane's removal leaves it: only where it comes within PLANE_LEFT x D of the object.
    plane = seen == len(instances) - 1
    keep = (seen >= 0) & (~plane | (np.linalg.norm(points - c, axis=1) < PLANE_LEFT * diameter))
    points, on_object = points[keep], seen[keep] == 0
    if len(points) < 4 * cfg.patch.points:
        return None
    p = cut_patches(points, diameter, cfg.patch, rng, patches=SCENE_PATCHES * m)
    labels = on_object[cKDTree(points).query(p.centres)[1]] if len(p) else np.zeros(0, bool)
    return (p, labels) if labels.any() and not labels.all() else None


def _fused(net: PatchVoteNet, p: Patches) -> torch.Tensor:
    f = torch.from_numpy
    with torch.no_grad():  # the network stays frozen; the head trains on these
        return net.fused(f(p.inputs), torch.arange(len(p)), f(p.neighbours), f(p.omega), f(p.geometry))


def train_objectness(folder: str | Path, scenes: int | None = None, minutes: float | None = None, seed: int = 0,
                     progress: bool = True) -> dict:
    """Train the objectness head of the checkpoint in ``folder`` (obj_XXXXXX/) on ``scenes`` rendered
    scenes (the same head on any machine, under any load; neither given: SCENES), or for ``minutes`` of
    wall time instead (as many scenes as fit), and write FOLDER/objectness.safetensors (atomically), its
    budget recorded. Returns: {"steps", "seconds", "auroc", "budget"} (the head's AUROC on HELD_OUT
    rendered scenes). Raises CheckpointError, ConfigError."""
    if scenes is not None and minutes is not None:
        raise ConfigError(f"objectness: give a number of scenes or a number of minutes, not both "
                          f"(got scenes={scenes}, minutes={minutes})")
    if minutes is None and scenes is None:
        scenes = SCENES
    if scenes is not None and not (isinstance(scenes, (int, np.integer)) and scenes >= 1):
        raise ConfigError(f"objectness: --scenes must be an integer >= 1, got {scenes!r}")
    if minutes is not None and not minutes > 0:
        raise ConfigError(f"objectness: --minutes must be > 0, got {minutes}")
    budget = f"{scenes} scenes" if scenes is not None else f"{minutes:g} min"
    folder = Path(folder)
    net, cfg, info = load_checkpoint(folder)
    for q in net.parameters():
        q.requires_grad_(False)
    rng = np.random.default_rng([seed, info.obj_id])
    torch.manual_seed(seed)
    shapes = clutter_shapes(rng)
    renderer = Renderer({0: load_mesh(folder / "model.ply"), **{i + 1: s for i, s in enumerate(shapes)}, "plane": _plane()})
    def scene() -> tuple[Patches, np.ndarray]:
        while (drawn := scene_patches(renderer, len(shapes), info.diameter, cfg, cfg.patch.patches, rng)) is None:
            pass
        return drawn

    held = [scene() for _ in range(HELD_OUT)]
    head = ObjectnessHead(net.pv.in_dim)
    opt = torch.optim.Adam(head.parameters(), lr=1e-3)
    start, steps = time.perf_counter(), 0
    bar = tqdm(desc=f"objectness obj {info.obj_id}", unit="scene", total=scenes, disable=not progress)
    more = (lambda: steps < scenes) if scenes is not None else (lambda: time.perf_counter() - start < 60 * minutes)
    while more():
        p, label = scene()
        y = torch.from_numpy(label.astype(np.float32))
        weight = torch.tensor((len(label) - label.sum()) / label.sum(), dtype=torch.float32)  # balance the classes
        loss = nn.functional.binary_cross_entropy_with_logits(head(_fused(net, p)), y, pos_weight=weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        steps += 1
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.3f}")
    bar.close()
    with torch.inference_mode():
        scores = np.concatenate([torch.sigmoid(head(_fused(net, p))).numpy() for p, _ in held])
    auroc = metrics.auroc(scores, np.concatenate([label for _, label in held]))
    state = {k: v.contiguous() for k, v in head.state_dict().items()}
    seconds = time.perf_counter() - start
    meta = {"weights_sha256": file_sha256(folder / "weights.safetensors"), "hidden": str(HIDDEN), "auroc": f"{auroc:.4f}",
            "steps": str(steps), "seconds": f"{seconds:.1f}", "budget": budget}
    atomic_write(folder / FILE, lambda tmp: save_file(state, str(tmp), metadata=meta))
    return {"steps": steps, "seconds": seconds, "auroc": auroc, "budget": budget}


def trained_head(folder: str | Path) -> dict | None:
    """What the objectness head of the checkpoint in ``folder`` was trained as, {"steps", "seconds",
    "auroc", "budget"} (None where unrecorded; budget: "N scenes" or "M min"), when it has one trained
    on its current weights; else None."""
    path = Path(folder) / FILE
    try:
        with safe_open(str(path), "pt") as fh:
            meta = fh.metadata() or {}
    except (SafetensorError, OSError, ValueError):
        return None
    if meta.get("weights_sha256") != file_sha256(Path(folder) / "weights.safetensors"):
        return None
    number = lambda k, kind: kind(meta[k]) if k in meta else None  # noqa: E731
    return {"steps": number("steps", int), "seconds": number("seconds", float), "auroc": number("auroc", float),
            "budget": meta.get("budget")}


def load_objectness(folder: str | Path, net: PatchVoteNet) -> ObjectnessHead | None:
    """The objectness head of the checkpoint in ``folder``, None when it has none. Raises
    CheckpointError when the file is unreadable or was trained on other network weights."""
    path = Path(folder) / FILE
    if not path.is_file():
        return None
    state, meta = read_safetensors(path, "objectness head")
    if meta.get("weights_sha256") != file_sha256(Path(folder) / "weights.safetensors"):
        raise CheckpointError(f"{path}: trained on other network weights than {Path(folder) / 'weights.safetensors'}; "
                              f"train it again: patchvote objectness --checkpoints {Path(folder).parent}")
    head = ObjectnessHead(net.pv.in_dim, int(meta.get("hidden", HIDDEN)))
    try:
        head.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the objectness head ({str(e).splitlines()[0]})") from None
    return head.eval()
