"""Scene layouts: a textured room (the enclosing box, seen from inside) with boxes and pillars.

World frame: z up, metres, the scene centre above the origin. Box ``0`` is the room; every ray
from a camera inside it hits something, so depth maps have no background.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import GroupmatchError
from .textures import TextureAtlas, list_photos, photo_texture, procedural_texture, texture_shape

PRESETS = ("easy", "occluded", "repetitive")

# For each face axis (the normal's axis) the world axes that run along texture u and v.
U_AXIS = np.array([1, 0, 0])
V_AXIS = np.array([2, 2, 1])


@dataclass
class Scene:
    """Axis-aligned boxes and, per face, how it is textured and shaded.

    ``lo``, ``hi`` (B, 3): box corners, box 0 the room. Face ``f = 6*b + 2*axis + side`` (side 0 is
    the face at ``lo``, 1 at ``hi``). Per face: ``tex`` (F,) texture id, ``texel`` (F,) world size
    of a texel, ``uv_offset`` (F, 2) in texels, ``shade`` (F,) brightness factor.
    """

    lo: np.ndarray
    hi: np.ndarray
    tex: np.ndarray
    texel: np.ndarray
    uv_offset: np.ndarray
    shade: np.ndarray
    atlas: TextureAtlas
    centre: np.ndarray
    camera_radius: float


def _face_normals(lo: np.ndarray) -> np.ndarray:
    """(F, 3) normals pointing into free space: outwards for boxes, inwards for the room."""
    normals = np.zeros((len(lo) * 6, 3))
    for f in range(len(normals)):
        b, axis, side = f // 6, (f % 6) // 2, f % 2
        sign = 1.0 if side == 1 else -1.0
        normals[f, axis] = -sign if b == 0 else sign
    return normals


def _place(rng, radius, sizes, boxes_xy, min_gap=0.15, tries=200):
    """Random non-overlapping footprints inside a disc of ``radius``: (index into sizes, centre,
    half-size) for those that found a place."""
    placed = []
    for k, half in enumerate(sizes):
        for _ in range(tries):
            r = radius * np.sqrt(rng.uniform(0, 1))
            phi = rng.uniform(0, 2 * np.pi)
            c = np.array([r * np.cos(phi), r * np.sin(phi)])
            if np.hypot(*(np.abs(c) + half)) > radius + 0.3:
                continue
            if not any(np.all(np.abs(c - c2) < half + h2 + min_gap) for c2, h2 in boxes_xy):
                break
        else:
            continue
        boxes_xy.append((c, half))
        placed.append((k, c, half))
    return placed


def _layout(rng: np.random.Generator, preset: str):
    """Room half-size, height, camera radius and the (lo, hi, group) list of objects.

    Objects sharing a ``group`` id >= 0 share texture and texture placement (repetitive preset).
    """
    objs: list[tuple[np.ndarray, np.ndarray, int]] = []
    footprints: list = []
    if preset == "easy":
        room, height, cam_r = 7.0, 4.5, 4.6
        halves = [rng.uniform(0.25, 0.65, 2) for _ in range(int(rng.integers(5, 8)))]
        for _, c, half in _place(rng, 2.4, halves, footprints):
            h = rng.uniform(0.4, 1.6)
            objs.append((np.r_[c - half, 0.0], np.r_[c + half, h], -1))
            if rng.random() < 0.4:  # a smaller box stacked on top
                top = half * rng.uniform(0.4, 0.8, 2)
                off = rng.uniform(-1, 1, 2) * (half - top)
                objs.append(
                    (np.r_[c + off - top, h], np.r_[c + off + top, h + rng.uniform(0.2, 0.6)], -1)
                )
    elif preset == "occluded":
        room, height, cam_r = 7.0, 4.5, 4.6
        halves = [rng.uniform(0.2, 0.6, 2) for _ in range(16)]
        halves += [np.full(2, rng.uniform(0.1, 0.18)) for _ in range(10)]
        for k, c, half in _place(rng, 3.4, halves, footprints, 0.1):
            h = rng.uniform(2.5, 3.5) if k >= 16 else rng.uniform(0.5, 2.2)
            objs.append((np.r_[c - half, 0.0], np.r_[c + half, h], -1))
    elif preset == "repetitive":
        room, height, cam_r = 7.0, 4.5, 4.6
        half, h = 0.3, 0.8
        for gx in np.linspace(-2.1, 2.1, 5):
            for gy in np.linspace(-2.1, 2.1, 5):
                if np.hypot(gx, gy) < 2.9:
                    c = np.array([gx, gy])
                    objs.append((np.r_[c - half, 0.0], np.r_[c + half, h], 0))
        for phi in np.linspace(0, 2 * np.pi, 6, endpoint=False) + np.pi / 6:
            c = 3.4 * np.array([np.cos(phi), np.sin(phi)])
            objs.append((np.r_[c - 0.12, 0.0], np.r_[c + 0.12, 3.0], 1))
    else:
        raise GroupmatchError(
            f"Unknown synthetic preset {preset!r}; choose one of {', '.join(PRESETS)}."
        )
    return room, height, cam_r, objs


def build_scene(
    rng: np.random.Generator, preset: str, width: int, textures: Path | None = None
) -> Scene:
    """Lay out the scene for ``preset`` and make its textures (texel size follows image width)."""
    room, height, cam_r, objs = _layout(rng, preset)
    lo = np.array([[-room, -room, 0.0]] + [o[0] for o in objs])
    hi = np.array([[room, room, height]] + [o[1] for o in objs])
    groups = [-1] + [o[2] for o in objs]
    photos = list_photos(textures) if textures is not None else None
    cache: dict = {}
    scale = 640.0 / width

    num_faces = 6 * len(lo)
    tex = np.zeros(num_faces, np.int64)
    texel = np.zeros(num_faces)
    uv_offset = np.zeros((num_faces, 2))
    images: list[np.ndarray] = []
    group_faces: dict[tuple[int, int], tuple[int, np.ndarray]] = {}
    for f in range(num_faces):
        b, axis = f // 6, (f % 6) // 2
        if b > 0 and axis == 2 and f % 2 == 0:
            tex[f], texel[f] = 0, 1.0  # box bottoms rest on the floor and are never seen
            continue
        size = hi[b] - lo[b]
        # Room surfaces are seen from further away: coarser texels there.
        t = (0.016, 0.016, 0.012 if f % 2 == 0 else 0.04)[axis] if b == 0 else 0.006
        t *= scale
        key = (groups[b], f % 6)
        if groups[b] >= 0 and key in group_faces:
            tex[f], uv_offset[f] = group_faces[key]
            texel[f] = t
            continue
        h, w = texture_shape(size[U_AXIS[axis]], size[V_AXIS[axis]], t)
        if photos is not None:
            images.append(photo_texture(rng, h, w, photos, cache))
        else:
            images.append(procedural_texture(rng, h, w))
        tex[f], texel[f] = len(images) - 1, t
        uv_offset[f] = rng.uniform(0, 1, 2) * (w, h) * 0.25
        if groups[b] >= 0:
            group_faces[key] = (tex[f], uv_offset[f])

    light = np.array([0.45, 0.3, 0.85])
    light /= np.linalg.norm(light)
    shade = 0.6 + 0.4 * np.clip(_face_normals(lo) @ light, 0, 1)
    return Scene(
        lo=lo,
        hi=hi,
        tex=tex,
        texel=texel,
        uv_offset=uv_offset,
        shade=shade,
        atlas=TextureAtlas.build(images),
        centre=np.array([0.0, 0.0, 0.7]),
        camera_radius=cam_r,
    )


def look_at(
    centre: np.ndarray, target: np.ndarray, roll: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) of a camera at ``centre`` looking at ``target`` (z up, no pitch limit).

    Camera frame as COLMAP/OpenCV: x right, y down, z forward.
    """
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])
    return R, -R @ centre


def camera_poses(
    rng: np.random.Generator, num_images: int, scene: Scene, spacing: float | None = None
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cameras on an arc around the scene, ``spacing`` degrees apart (default ~10), at slightly
    varying heights, each looking near the scene centre. Views that do not fit on one turn go
    on further rings, spread between 1 m below and above the first, each ring shifted by a
    fraction of a step, so that neighbours on different rings are also far apart."""
    if spacing is None:
        step_deg, per_ring = min(10.0, 360.0 / num_images), num_images
    else:
        step_deg = float(spacing)
        per_ring = max(1, int(360.0 // step_deg))
    rings = -(-num_images // per_ring)
    step = np.radians(step_deg)
    start = rng.uniform(0, 2 * np.pi)
    phase = rng.uniform(0, 2 * np.pi)
    poses = []
    for k in range(num_images):
        ring, slot = divmod(k, per_ring)
        lift = 0.0 if rings == 1 else 2.0 * ring / (rings - 1) - 1.0
        phi = start + (slot + ring / rings + rng.uniform(-0.1, 0.1)) * step
        r = scene.camera_radius * rng.uniform(0.95, 1.05)
        z = 1.7 + 0.35 * np.sin(phase + 0.7 * k) + rng.uniform(-0.05, 0.05) + lift
        centre = np.array([r * np.cos(phi), r * np.sin(phi), z])
        target = scene.centre + rng.uniform(-0.3, 0.3, 3) * (1, 1, 0.5)
        poses.append(look_at(centre, target, roll=rng.uniform(-0.05, 0.05)))
    return poses
