"""The RGB image of a synthetic frame: procedural textures, Lambertian shading, sensor-like jitter.

Good enough for a segmentation network to learn object silhouettes against a textured table and a
cluttered background; cast shadows (computed by the scene generator) and specular highlights
(``blinn_phong``) when asked for. ``dead_leaves`` paints the busy, sharp-edged
clutter of a real desk: overlapping shapes whose sizes follow the r^-3 law of natural images (the
"dead leaves" model), flat-coloured or patterned (stripes, checkers, fine noise).
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["smooth_noise", "dead_leaves", "table_texture", "background_image", "shade", "blinn_phong", "finish_rgb"]


def smooth_noise(shape: tuple[int, int], cells: int, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 in [0, 1]: uniform noise on a coarse grid of about ``cells`` cells along the
    longer side, bicubically upsampled."""
    h, w = shape
    gh, gw = max(2, round(cells * h / max(h, w))), max(2, round(cells * w / max(h, w)))
    grid = rng.random((gh, gw)).astype(np.float32)
    return np.clip(cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)


def _patterns(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """(4, H, W) float32 in [0, 1]: stripes, a checkerboard (random angles and periods), fine noise,
    and 1 (flat)."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    out = np.ones((4, h, w), np.float32)
    a, b = rng.uniform(0, np.pi, 2)
    out[0] = np.sin((np.cos(a) * u + np.sin(a) * v) * np.float32(2 * np.pi / rng.uniform(3, 20))) > 0
    period = rng.uniform(6, 40)
    cu, cv = (np.cos(b) * u + np.sin(b) * v) / period, (-np.sin(b) * u + np.cos(b) * v) / period
    out[1] = (np.floor(cu) + np.floor(cv)) % 2
    out[2] = rng.random((h, w), dtype=np.float32)
    return out


def dead_leaves(base: np.ndarray, rng: np.random.Generator, count: int, radius_px: tuple[float, float],
                cover: float = 1.0) -> np.ndarray:
    """``base`` (H, W, 3) float in [0, 1] with ``count`` discs, ellipses and rotated rectangles painted
    over it back to front, radii drawn with density r^-3 in ``radius_px``, muted colours, each flat or,
    one in two, patterned (see ``_patterns``); ``cover``: the share of shapes painted (< 1 leaves more
    of the base). Returns: (H, W, 3) float32."""
    h, w = base.shape[:2]
    ids = np.full((h, w), -1, np.int32)
    r0, r1 = (float(r) ** -2 for r in radius_px)
    radii = (r0 - rng.random(count) * (r0 - r1)) ** -0.5
    for i, r in enumerate(radii):
        if rng.random() > cover:
            continue
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        kind, angle = rng.integers(3), rng.uniform(0, 180)
        axes = (max(1, int(r)), max(1, int(r * rng.uniform(0.3, 1.0))))
        if kind == 0:
            cv2.circle(ids, c, axes[0], i, -1)
        elif kind == 1:
            cv2.ellipse(ids, c, axes, angle, 0, 360, i, -1)
        else:
            box = cv2.boxPoints(((c[0], c[1]), (2 * axes[0], 2 * axes[1]), angle))
            cv2.fillPoly(ids, [np.round(box).astype(np.int32)], i)
    colours = rng.uniform(0.03, 0.97, (count, 3)).astype(np.float32)
    mean = colours.mean(1, keepdims=True)  # many muted colours and greys: papers, plastics, metals
    colours = mean + (colours - mean) * (rng.random((count, 1)) ** 2).astype(np.float32)
    pattern = np.where(rng.random(count) < 0.5, rng.integers(0, 3, count), 3)
    strength = rng.uniform(0.3, 1.0, count).astype(np.float32)
    fields = _patterns((h, w), rng)
    painted = ids >= 0
    i = ids[painted]
    k = strength[i]
    texture = fields[pattern[i], *np.nonzero(painted)]
    out = np.array(base, dtype=np.float32)
    out[painted] = colours[i] * (1 - k + k * texture)[:, None]
    return out


def table_texture(size_px: int, rng: np.random.Generator) -> np.ndarray:
    """A square (size_px, size_px, 3) float32 texture in [0, 1] for the table top: a random base
    colour, wood-like stripes along a random direction, blotches and a tile grid."""
    base = rng.uniform(0.25, 0.85, 3)
    u, v = np.meshgrid(np.linspace(0, 1, size_px), np.linspace(0, 1, size_px))
    a = rng.uniform(0, np.pi)
    warp = smooth_noise((size_px, size_px), 6, rng)
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * (rng.uniform(8, 40) * (np.cos(a) * u + np.sin(a) * v) + 2 * warp))
    blotch = smooth_noise((size_px, size_px), 12, rng)
    shade = 0.7 + 0.15 * stripes + 0.2 * blotch + 0.05 * rng.random((size_px, size_px))
    tiles = rng.integers(2, 8)
    grid = (np.minimum((u * tiles) % 1, (v * tiles) % 1) < 0.01) & (rng.random() < 0.5)
    shade = np.where(grid, shade * 0.6, shade)
    return np.clip(shade[..., None] * base, 0.0, 1.0).astype(np.float32)


def background_image(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) float32 in [0, 1]: smooth colour fields and random rectangles (walls, shelves, ...)."""
    h, w = shape
    img = np.stack([smooth_noise(shape, 4, rng) for _ in range(3)], axis=-1) * 0.6 + 0.2
    for _ in range(rng.integers(3, 10)):
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        x1, y1 = x0 + rng.integers(20, w // 2), y0 + rng.integers(20, h // 2)
        img[y0:y1, x0:x1] = rng.uniform(0.1, 0.9, 3)
    return img.astype(np.float32)


def shade(albedo: np.ndarray, normals: np.ndarray, light: np.ndarray, ambient: float,
          lit: np.ndarray | None = None, highlight: np.ndarray | None = None) -> np.ndarray:
    """Lambertian shading. Args: albedo (H, W, 3) in [0, 1]; normals (H, W, 3) unit, camera frame,
    facing the camera; light (3,) or per pixel (H, W, 3) unit direction toward the light, camera
    frame; ambient in [0, 1]; lit (H, W) in [0, 1]: the share of the light each pixel sees (None:
    all of it); highlight (H, W): specular light added where lit (None: none).
    Returns: (H, W, 3) float32 in [0, 1]."""
    light = np.asarray(light, dtype=np.float32)
    lambert = np.clip(normals @ light if light.ndim == 1 else (normals * light).sum(-1), 0.0, 1.0)
    direct = lambert if lit is None else lambert * lit
    out = albedo * (ambient + (1 - ambient) * direct)[..., None]
    if highlight is not None:
        out = out + (highlight if lit is None else highlight * lit)[..., None]
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def blinn_phong(normals: np.ndarray, light: np.ndarray, view: np.ndarray, strength: np.ndarray,
                shininess: np.ndarray) -> np.ndarray:
    """Specular highlights (Blinn-Phong). Args: normals, light, view (H, W, 3) unit, camera frame
    (light and view toward the light and the camera); strength, shininess (H, W) per pixel.
    Returns: (H, W) float32 >= 0."""
    half = light + view
    half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-6)
    cos = np.clip((normals * half).sum(-1), 0.0, 1.0)
    return (strength * cos ** shininess).astype(np.float32)


def finish_rgb(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Camera-like finish: per-channel gain, brightness, a slight blur and uniform pixel noise.
    Args: img (H, W, 3) float in [0, 1]. Returns: (H, W, 3) uint8."""
    gain = rng.uniform(0.9, 1.1, 3) * rng.uniform(0.8, 1.2)
    out = cv2.GaussianBlur((img * gain.astype(np.float32)).astype(np.float32), (0, 0), rng.uniform(0.3, 0.8))
    # Zero-mean uniform pixel noise of standard deviation 1-4 grey levels (cheaper than Gaussian).
    spread = np.float32(rng.uniform(1.0, 4.0) * np.sqrt(12.0))
    out = out * np.float32(255) + (rng.random(out.shape, dtype=np.float32) - np.float32(0.5)) * spread
    return np.clip(out + np.float32(0.5), 0, 255).astype(np.uint8)
