"""Textures for synthetic scenes: procedural (noise + shapes) or photo mosaics, with mip levels.

All textures of a scene live in one :class:`TextureAtlas`: a flat ``(T, 3)`` uint8 texel array that
holds every mip level of every texture, so one fancy-index gather samples all pixels at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import GroupmatchError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
MIP_LEVELS = 6  # sizes are rounded up to a multiple of 2**(MIP_LEVELS-1) so levels align exactly
_ALIGN = 2 ** (MIP_LEVELS - 1)


def texture_shape(
    extent_u: float, extent_v: float, texel: float, cap: int = 2048
) -> tuple[int, int]:
    """(height, width) in texels that cover a face of ``extent_u x extent_v`` world units."""

    def side(extent: float) -> int:
        n = int(np.ceil(extent / texel))
        return int(min(cap, max(_ALIGN * 2, -(-n // _ALIGN) * _ALIGN)))

    return side(extent_v), side(extent_u)


def fractal_noise(rng: np.random.Generator, h: int, w: int, beta: float = 0.45) -> np.ndarray:
    """(h, w, 3) float32 coloured multi-octave noise, one octave per power of two from one texel
    to the whole texture; octave ``l`` has amplitude ``2**(l*beta)`` and its own colour mix.

    Built coarse to fine: upsample the running sum by two, add the next octave (cost ~ one image).
    """
    levels = max(1, int(np.ceil(np.log2(max(h, w)))) - 1)
    hp = -(-h // 2**levels) * 2**levels
    wp = -(-w // 2**levels) * 2**levels
    acc = None
    for lvl in range(levels, -1, -1):
        shape = (hp >> lvl, wp >> lvl)
        mix = rng.normal(0.0, 1.0, (3, 3)).astype(np.float32) * np.float32(2.0 ** (lvl * beta))
        octave = (rng.random((*shape, 3), np.float32) - np.float32(0.5)) @ mix
        acc = octave if acc is None else octave + cv2.resize(acc, shape[::-1], cv2.INTER_LINEAR)
    return acc[:h, :w]


def procedural_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8 texture with structure at every scale: coloured multi-octave noise
    overlaid with random anti-aliased shapes and strokes from 2 texels up to a third of the size."""
    img = fractal_noise(rng, h, w)
    img -= img.mean((0, 1))
    img *= rng.uniform(45.0, 70.0) / (img.std() + 1e-6)
    img += rng.uniform(60.0, 190.0, 3).astype(np.float32)
    canvas = np.clip(img, 0, 255).astype(np.uint8)

    # Shape sizes are log-uniform, so there are many small ones and few large ones; the largest
    # are drawn first so the small ones stay visible on top.
    lo, hi = np.log(2.0), np.log(max(4.0, min(h, w) / 3.0))
    n_shapes = int(h * w / 350)
    sizes = np.sort(np.exp(rng.uniform(lo, hi, n_shapes)) * np.exp(rng.uniform(0, 0.5, n_shapes)))
    sizes = sizes[::-1]
    kinds = rng.integers(0, 5, n_shapes)
    centres = rng.uniform(0, 1, (n_shapes, 2)) * (w, h)
    colours = rng.integers(0, 256, (n_shapes, 3))
    angles = rng.uniform(0, 2 * np.pi, n_shapes)
    for s, k, (x, y), col, a in zip(sizes, kinds, centres, colours, angles, strict=True):
        colour = tuple(int(c) for c in col)
        c = (int(x * 16), int(y * 16))  # 4 fractional bits for sub-texel positions
        r = max(1, int(s * 8))
        if k == 0:
            thick = -1 if rng.random() < 0.6 else max(1, int(s / 6))
            cv2.circle(canvas, c, r, colour, thick, cv2.LINE_AA, 4)
        elif k == 1:
            axes = (r, max(1, int(r * rng.uniform(0.2, 1.0))))
            cv2.ellipse(canvas, c, axes, float(np.degrees(a)), 0, 360, colour, -1, cv2.LINE_AA, 4)
        elif k == 2:
            n = int(rng.integers(3, 7))
            phi = a + np.sort(rng.uniform(0, 2 * np.pi, n))
            rad = s * rng.uniform(0.4, 1.0, n)
            pts = np.stack([x + rad * np.cos(phi), y + rad * np.sin(phi)], -1)
            cv2.fillPoly(canvas, [np.round(pts * 16).astype(np.int32)], colour, cv2.LINE_AA, 4)
        else:
            n = int(rng.integers(2, 6))
            steps = rng.normal(0, s, (n, 2))
            pts = np.array([x, y]) + np.cumsum(steps, 0)
            thick = max(1, int(round(s / rng.uniform(3, 10))))
            pts = np.round(pts * 16).astype(np.int32)
            cv2.polylines(canvas, [pts], False, colour, thick, cv2.LINE_AA, 4)

    grain = rng.standard_normal((h, w, 1), np.float32) * np.float32(6.0)
    return np.clip(canvas.astype(np.float32) + grain, 0, 255).astype(np.uint8)


def list_photos(folder: Path) -> list[Path]:
    """Sorted image files in ``folder`` (recursively); error if there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise GroupmatchError(f"Texture folder {folder} does not exist or is not a folder.")
    photos = sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if not photos:
        raise GroupmatchError(
            f"No images ({', '.join(IMAGE_SUFFIXES)}) in texture folder {folder}."
        )
    return photos


def photo_texture(
    rng: np.random.Generator, h: int, w: int, photos: list[Path], cache: dict
) -> np.ndarray:
    """(h, w, 3) uint8 mosaic of randomly chosen, flipped and scaled photos at about native size."""
    canvas = np.zeros((h, w, 3), np.uint8)
    y = 0
    while y < h:
        x = 0
        row_h = 0
        while x < w:
            path = photos[int(rng.integers(len(photos)))]
            if path not in cache:
                img = cv2.imread(str(path), cv2.IMREAD_COLOR)
                if img is None:
                    raise GroupmatchError(f"Cannot read texture image {path}.")
                cache[path] = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            img = cache[path]
            scale = rng.uniform(0.6, 1.0)
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            flip = int(rng.integers(-1, 3))
            if flip < 2:
                img = cv2.flip(img, flip)
            ph, pw = min(img.shape[0], h - y), min(img.shape[1], w - x)
            canvas[y : y + ph, x : x + pw] = img[:ph, :pw]
            x += pw
            row_h = max(row_h, ph)
        y += row_h
    return canvas


@dataclass
class TextureAtlas:
    """Every mip level of every texture, flattened into one texel array.

    ``texels`` (T, 3) uint8; ``offset``, ``width``, ``height``: (num_textures, MIP_LEVELS) int32,
    level ``l`` of texture ``k`` is ``texels[offset[k,l] : offset[k,l] + height*width]`` row-major.
    """

    texels: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray

    def __post_init__(self) -> None:
        # One uint32 per texel (RGB + padding): a 1-D gather is much faster than gathering rows.
        rgba = np.zeros((len(self.texels), 4), np.uint8)
        rgba[:, :3] = self.texels
        self.packed = rgba.view(np.uint32)[:, 0]

    @classmethod
    def build(cls, textures: list[np.ndarray]) -> TextureAtlas:
        chunks, offsets, widths, heights = [], [], [], []
        total = 0
        for tex in textures:
            level = tex
            row_o, row_w, row_h = [], [], []
            for _ in range(MIP_LEVELS):
                row_o.append(total)
                row_h.append(level.shape[0])
                row_w.append(level.shape[1])
                chunks.append(level.reshape(-1, 3))
                total += level.shape[0] * level.shape[1]
                level = cv2.pyrDown(level)
            offsets.append(row_o)
            widths.append(row_w)
            heights.append(row_h)
        return cls(
            np.concatenate(chunks),
            np.array(offsets, np.int32),
            np.array(widths, np.int32),
            np.array(heights, np.int32),
        )

    def _bilinear(self, tex: np.ndarray, level: np.ndarray, u: np.ndarray, v: np.ndarray):
        w, h = self.width[tex, level], self.height[tex, level]
        scale = np.ldexp(np.float32(1.0), -level).astype(np.float32)
        x = u.astype(np.float32) * scale - 0.5
        y = v.astype(np.float32) * scale - 0.5
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        x0, y0 = x0.astype(np.int32) % w, y0.astype(np.int32) % h
        x1, y1 = x0 + 1, y0 + 1
        x1[x1 == w] = 0
        y1[y1 == h] = 0
        row0 = self.offset[tex, level] + y0 * w
        row1 = self.offset[tex, level] + y1 * w
        packed = self.packed

        def get(idx):
            return packed[idx].view(np.uint8).reshape(-1, 4)[:, :3].astype(np.float32)

        top = get(row0 + x0) * (1 - fx) + get(row0 + x1) * fx
        bot = get(row1 + x0) * (1 - fx) + get(row1 + x1) * fx
        return top * (1 - fy) + bot * fy

    def sample(self, tex: np.ndarray, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """Trilinear lookup, wrapping at the borders.

        tex (M,) texture ids; u, v (M,) level-0 texel coordinates (texel centres at +0.5);
        lod (M,) log2 of the footprint in texels. Returns (M, 3) float32 in [0, 255].
        """
        lod = np.clip(lod, 0.0, MIP_LEVELS - 1.0)
        l0 = np.minimum(lod.astype(np.int32), MIP_LEVELS - 2)
        f = (lod - l0).astype(np.float32)
        out = self._bilinear(tex, l0, u, v)
        blend = np.flatnonzero(f > 0)  # magnified samples only need level 0
        if len(blend):
            fb = f[blend, None]
            upper = self._bilinear(tex[blend], l0[blend] + 1, u[blend], v[blend])
            out[blend] = out[blend] * (1 - fb) + upper * fb
        return out
