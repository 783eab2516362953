"""Vectorised numpy ray-caster for axis-aligned boxes (the room is a box seen from inside).

Pixel convention as COLMAP: the centre of pixel (col, row) is at (col + 0.5, row + 0.5).
Rays are ``C + s * d`` with ``d = R^T K^-1 (u, v, 1)``, so the ray parameter ``s`` is the z-depth.
"""

from __future__ import annotations

import numpy as np

from .scene import U_AXIS, V_AXIS, Scene


def ray_directions(K: np.ndarray, R: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) float32 world directions through pixel centres, scaled to unit camera z."""
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    y = (v - K[1, 2]) / K[1, 1]
    x = (u[None, :] - K[0, 2] - K[0, 1] * y[:, None]) / K[0, 0]
    cam = np.stack(np.broadcast_arrays(x, y[:, None], np.ones((1, 1))), -1)
    return (cam @ R).astype(np.float32)


def _screen_rect(K, R, t, lo, hi, width, height):
    """Pixel rows/cols (r0, r1, c0, c1) that can see the box, or None if it is behind the camera."""
    corners = np.stack(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij"), -1).reshape(-1, 3)
    cam = corners @ R.T + t
    if np.all(cam[:, 2] <= 1e-6):
        return None
    if np.any(cam[:, 2] <= 1e-6):
        return 0, height, 0, width
    uvw = cam @ K.T
    uv = uvw[:, :2] / uvw[:, 2:]
    c0, r0 = np.floor(uv.min(0) - 0.5).astype(int) - 1
    c1, r1 = np.ceil(uv.max(0) - 0.5).astype(int) + 2
    r0, r1 = max(r0, 0), min(r1, height)
    c0, c1 = max(c0, 0), min(c1, width)
    if r0 >= r1 or c0 >= c1:
        return None
    return r0, r1, c0, c1


def _axis_of(value, a0, a1) -> np.ndarray:
    """Index 0, 1 or 2 of the component (a0, a1, or the other one) equal to ``value``."""
    return np.where(a0 == value, 0, np.where(a1 == value, 1, 2))


def cast(
    scene: Scene, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hit of every pixel's ray.

    Returns depth (H, W) float32 z-depth, face (H, W) int64 face id (see :class:`Scene`) and
    dirs (H, W, 3) float32 ray directions.
    """
    centre = (-R.T @ t).astype(np.float32)
    dirs = ray_directions(K, R, width, height)
    d = [dirs[..., k] for k in range(3)]
    inv = [(1.0 / np.where(np.abs(c) < 1e-12, np.float32(1e-12), c)).astype(np.float32) for c in d]
    lo, hi = scene.lo.astype(np.float32), scene.hi.astype(np.float32)

    # The room: the camera is inside, so the hit is where the ray leaves it.
    far = [
        np.maximum((lo[0, k] - centre[k]) * inv[k], (hi[0, k] - centre[k]) * inv[k])
        for k in range(3)
    ]
    depth = np.minimum(np.minimum(far[0], far[1]), far[2])
    axis = _axis_of(depth, far[0], far[1])
    d_axis = np.where(axis == 0, d[0], np.where(axis == 1, d[1], d[2]))
    face = 2 * axis + (d_axis > 0)

    for b in range(1, len(lo)):
        rect = _screen_rect(K, R, t, scene.lo[b], scene.hi[b], width, height)
        if rect is None:
            continue
        win = np.s_[rect[0] : rect[1], rect[2] : rect[3]]
        near, far = [], []
        for k in range(3):
            t1 = (lo[b, k] - centre[k]) * inv[k][win]
            t2 = (hi[b, k] - centre[k]) * inv[k][win]
            near.append(np.minimum(t1, t2))
            far.append(np.maximum(t1, t2))
        t_near = np.maximum(np.maximum(near[0], near[1]), near[2])
        t_far = np.minimum(np.minimum(far[0], far[1]), far[2])
        depth_w = depth[win]
        hit = (t_near <= t_far) & (t_near > 0) & (t_near < depth_w)
        if not hit.any():
            continue
        tn = t_near[hit]
        axis = _axis_of(tn, near[0][hit], near[1][hit])
        d_axis = np.choose(axis, [d[0][win][hit], d[1][win][hit], d[2][win][hit]])
        depth_w[hit] = tn
        face[win][hit] = 6 * b + 2 * axis + (d_axis < 0)
    return depth, face, dirs


def shade(
    scene: Scene, K: np.ndarray, R: np.ndarray, t: np.ndarray, depth, face, dirs
) -> np.ndarray:
    """(H, W, 3) float32 colours of the hit points from :func:`cast`, with trilinear mip lookup."""
    h, w = depth.shape
    depth, face = depth.reshape(-1), face.reshape(-1)
    centre = (-R.T @ t).astype(np.float32)
    p = [centre[k] + depth * dirs[..., k].reshape(-1) for k in range(3)]
    axis = (face % 6) // 2
    # Texture coordinates per face: u = p_u * a + b, v = -p_v * a + c (texels, from box corner).
    b = np.arange(len(scene.tex)) // 6
    fa = (np.arange(len(scene.tex)) % 6) // 2
    inv_texel = 1.0 / scene.texel
    u_bias = scene.uv_offset[:, 0] - scene.lo[b, U_AXIS[fa]] * inv_texel
    v_bias = scene.uv_offset[:, 1] + scene.hi[b, V_AXIS[fa]] * inv_texel
    a = inv_texel.astype(np.float32)[face]
    u = np.where(axis == 0, p[1], p[0]) * a + u_bias.astype(np.float32)[face]
    v = v_bias.astype(np.float32)[face] - np.where(axis == 2, p[1], p[2]) * a

    # Footprint of one sample on the surface, stretched by the slant (geometric mean of the axes).
    dx, dy, dz = (dirs[..., k].reshape(-1) for k in range(3))
    norm = np.sqrt(dx * dx + dy * dy + dz * dz)
    cos = np.abs(np.where(axis == 0, dx, np.where(axis == 1, dy, dz))) / norm
    f = np.float32(np.sqrt(K[0, 0] * K[1, 1]))
    footprint = depth * norm * a / (f * np.sqrt(np.maximum(cos, np.float32(0.05))))
    lod = np.log2(np.maximum(footprint, np.float32(1e-6)))
    colour = scene.atlas.sample(scene.tex[face], u, v, lod)
    colour *= scene.shade.astype(np.float32)[face][:, None]
    return colour.reshape(h, w, 3)


def render_view(
    scene: Scene,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    width: int,
    height: int,
    supersample: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """RGB image (H, W, 3) uint8, box-filtered from ``supersample**2`` rays per pixel, and the
    z-depth (H, W) float32 of the ray through each pixel centre."""
    s = supersample
    K_s = np.diag([s, s, 1.0]) @ K
    depth_s, face_s, dirs_s = cast(scene, K_s, R, t, width * s, height * s)
    colour = shade(scene, K_s, R, t, depth_s, face_s, dirs_s)
    colour = colour.reshape(height, s, width, s, 3).mean((1, 3))
    image = np.clip(np.round(colour), 0, 255).astype(np.uint8)
    if s == 1:
        return image, depth_s
    depth, _, _ = cast(scene, K, R, t, width, height)
    return image, depth
