"""Exports of a reconstruction for other tools: COLMAP text, a coloured PLY point cloud and
nerfstudio's ``transforms.json`` (NeRF / Gaussian splatting).

nerfstudio's conventions, as its COLMAP converter writes them:

- ``transform_matrix`` is camera-to-world in OpenGL axes (x right, y up, z backwards), i.e.
  COLMAP's camera frame (x right, y down, z forwards) with its y and z axes flipped;
- the world is turned by ``applied_transform`` (3, 4) = [x, z, -y] (COLMAP's y points down in most
  captures, nerfstudio's z up), and ``sparse_pc.ply`` holds the points in that turned world;
- intrinsics are in pixels with COLMAP's principal-point convention (centre of the top-left pixel
  at (0.5, 0.5)), shared at the top level or per frame when images have different cameras.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pycolmap

from .errors import GroupmatchError

FORMATS = ("colmap-text", "ply", "nerfstudio")
COLMAP_TEXT_FILES = ("cameras.txt", "images.txt", "points3D.txt", "rigs.txt", "frames.txt")
# nerfstudio's world turn: new (x, y, z) = (x, z, -y)
APPLIED_TRANSFORM = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0]])
# COLMAP model -> (nerfstudio camera_model, distortion keys in the order of COLMAP's extra params)
NERFSTUDIO_CAMERAS = {
    "SIMPLE_PINHOLE": ("PINHOLE", ()),
    "PINHOLE": ("PINHOLE", ()),
    "SIMPLE_RADIAL": ("OPENCV", ("k1",)),
    "RADIAL": ("OPENCV", ("k1", "k2")),
    "OPENCV": ("OPENCV", ("k1", "k2", "p1", "p2")),
    "OPENCV_FISHEYE": ("OPENCV_FISHEYE", ("k1", "k2", "k3", "k4")),
}
_ZERO_KEYS = {"OPENCV": ("k1", "k2", "p1", "p2"), "OPENCV_FISHEYE": ("k1", "k2", "k3", "k4")}


def image_dir_of(out_dir: Path | str, image_dir: Path | str | None = None) -> Path:
    """The photo folder of a run: ``image_dir`` if given, else ``image_dir`` in OUT/state.json."""
    out_dir = Path(out_dir)
    if image_dir is None:
        state_path = out_dir / "state.json"
        try:
            image_dir = json.loads(state_path.read_text()).get("image_dir")
        except (OSError, ValueError, AttributeError):
            image_dir = None
        if image_dir is None:
            raise GroupmatchError(
                f"{out_dir} does not record its image folder: pass --images DIR "
                "(the folder given to 'groupmatch reconstruct')"
            )
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise GroupmatchError(f"image folder {image_dir} does not exist: pass --images DIR")
    return image_dir


def model_path(out_dir: Path | str, model: int = 0) -> Path:
    """OUT/sparse/<model>, checked to hold a COLMAP model."""
    out_dir = Path(out_dir)
    sparse = out_dir / "sparse"
    path = sparse / str(model)
    if not (path / "images.bin").is_file() and not (path / "images.txt").is_file():
        models = sorted(int(p.name) for p in sparse.glob("*") if p.name.isdigit())
        if not models:
            raise GroupmatchError(
                f"{sparse} holds no model: run 'groupmatch reconstruct IMAGES {out_dir}' first"
            )
        raise GroupmatchError(
            f"{path} is not a model: choose --model from {', '.join(map(str, models))}"
        )
    return path


def load_model(out_dir: Path | str, model: int = 0) -> pycolmap.Reconstruction:
    return pycolmap.Reconstruction(model_path(out_dir, model))


def point_cloud(rec: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float64 positions and (N, 3) uint8 RGB colours of the 3D points, by point id."""
    ids = sorted(rec.point3D_ids())
    xyz = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
    rgb = np.array([rec.points3D[i].color for i in ids], np.uint8).reshape(-1, 3)
    return xyz, rgb


def write_ply(path: Path | str, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    """Binary little-endian PLY with float x, y, z and uchar red, green, blue; atomic."""
    path = Path(path)
    xyz, rgb = np.asarray(xyz).reshape(-1, 3), np.asarray(rgb).reshape(-1, 3)
    dtype = [(k, "<f4") for k in "xyz"] + [(k, "u1") for k in ("red", "green", "blue")]
    data = np.empty(len(xyz), dtype)
    for k, col in zip("xyz", xyz.T, strict=True):
        data[k] = col
    for k, col in zip(("red", "green", "blue"), rgb.T, strict=True):
        data[k] = col
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(data)}\n"
        + "".join(f"property float {k}\n" for k in "xyz")
        + "".join(f"property uchar {k}\n" for k in ("red", "green", "blue"))
        + "end_header\n"
    )
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fd:
        fd.write(header.encode("ascii"))
        fd.write(data.tobytes())
    os.replace(tmp, path)
    return path


_PLY_TYPES = {
    "char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
    "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
    "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8",
}  # fmt: skip


def read_ply(path: Path | str) -> dict[str, np.ndarray]:
    """The vertex properties of a PLY file (ASCII or binary, one ``vertex`` element) by name."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path} is not a PLY file")
    header = raw[:end].decode("ascii").splitlines()
    fmt = next(line.split()[1] for line in header if line.startswith("format"))
    count, props, element = 0, [], None
    for line in header:
        parts = line.split()
        if parts[0] == "element":
            element = parts[1]
            if element == "vertex":
                count = int(parts[2])
        elif parts[0] == "property" and element == "vertex":
            if parts[1] == "list":
                raise ValueError(f"{path}: list properties of vertices are not supported")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    body = raw[end + len(b"end_header\n") :]
    if fmt == "ascii":
        values = np.array(body.split()[: count * len(props)], np.float64).reshape(count, -1)
        return {k: values[:, i].astype(t) for i, (k, t) in enumerate(props)}
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}[fmt]
    data = np.frombuffer(body, [(k, order + t) for k, t in props], count=count)
    return {k: data[k].copy() for k, _ in props}


def _check_free(paths: list[Path], overwrite: bool) -> None:
    for path in paths:
        if path.exists() and not overwrite:
            raise GroupmatchError(f"{path} exists: pass --overwrite to replace it")


def export_colmap_text(rec: pycolmap.Reconstruction, output: Path, overwrite: bool = False) -> Path:
    """COLMAP's text model (cameras.txt, images.txt, points3D.txt, ...) in the folder ``output``."""
    if output.exists() and not output.is_dir():
        raise GroupmatchError(f"{output} is a file: colmap-text writes a folder, choose another")
    spaced = sorted(im.name for im in rec.images.values() if any(c.isspace() for c in im.name))
    if spaced:
        # COLMAP's reader takes a name up to its first space: the model would not read back
        raise GroupmatchError(
            f"image name {spaced[0]!r} ({len(spaced)} such) holds a space, which COLMAP's text "
            "format cannot hold: rename the photos, or read the binary model OUT/sparse/N"
        )
    _check_free([output / n for n in COLMAP_TEXT_FILES], overwrite)
    output.mkdir(parents=True, exist_ok=True)
    rec.write_text(str(output))
    return output


def export_ply(rec: pycolmap.Reconstruction, output: Path, overwrite: bool = False) -> Path:
    """The 3D points with their colours as a PLY file."""
    if output.is_dir():
        raise GroupmatchError(f"{output} is a folder: give the .ply file to write")
    _check_free([output], overwrite)
    output.parent.mkdir(parents=True, exist_ok=True)
    return write_ply(output, *point_cloud(rec))


def nerfstudio_camera(camera: pycolmap.Camera) -> dict:
    """nerfstudio's intrinsics of one COLMAP camera: camera_model, fl_x, fl_y, cx, cy, w, h, k*."""
    model = camera.model.name
    if model not in NERFSTUDIO_CAMERAS:
        raise GroupmatchError(
            f"camera {camera.camera_id} is {model}, which transforms.json cannot describe: "
            f"reconstruct with --camera-model one of {', '.join(NERFSTUDIO_CAMERAS)}"
        )
    kind, keys = NERFSTUDIO_CAMERAS[model]
    out = {
        "camera_model": kind,
        "fl_x": float(camera.focal_length_x),
        "fl_y": float(camera.focal_length_y),
        "cx": float(camera.principal_point_x),
        "cy": float(camera.principal_point_y),
        "w": int(camera.width),
        "h": int(camera.height),
    }
    out.update({k: 0.0 for k in _ZERO_KEYS.get(kind, ())})
    extra = [float(camera.params[i]) for i in camera.extra_params_idxs()]
    out.update(dict(zip(keys, extra, strict=True)))
    return out


def nerfstudio_pose(cam_from_world: np.ndarray) -> np.ndarray:
    """(4, 4) nerfstudio ``transform_matrix`` from COLMAP's (3, 4) cam_from_world."""
    w2c = np.eye(4)
    w2c[:3] = cam_from_world
    c2w = np.linalg.inv(w2c)
    c2w[:3, 1:3] *= -1  # OpenCV camera axes -> OpenGL
    return np.vstack([APPLIED_TRANSFORM @ c2w, [0, 0, 0, 1]])


def nerfstudio_transforms(
    rec: pycolmap.Reconstruction, image_dir: Path, json_dir: Path, ply_file: str | None = None
) -> dict:
    """The contents of ``transforms.json`` for the registered images of ``rec``, sorted by name;
    ``file_path`` is relative to ``json_dir``."""
    images = sorted((rec.images[i] for i in rec.reg_image_ids()), key=lambda im: im.name)
    if not images:
        raise GroupmatchError("the model has no registered image: nothing to export")
    cameras = {im.camera_id: nerfstudio_camera(rec.cameras[im.camera_id]) for im in images}
    shared = len(cameras) == 1
    frames = []
    for im in images:
        path = image_dir / im.name
        if not path.is_file():
            raise GroupmatchError(
                f"{path} does not exist: pass --images DIR, the folder given to reconstruct"
            )
        frame = {
            "file_path": Path(os.path.relpath(path.resolve(), json_dir.resolve())).as_posix(),
            "transform_matrix": nerfstudio_pose(im.cam_from_world().matrix()).tolist(),
            "colmap_im_id": int(im.image_id),
        }
        if not shared:
            frame.update(cameras[im.camera_id])
        frames.append(frame)
    out = dict(next(iter(cameras.values()))) if shared else {}
    out["frames"] = frames
    out["applied_transform"] = APPLIED_TRANSFORM.tolist()
    if ply_file:
        out["ply_file_path"] = ply_file
    return out


def export_nerfstudio(
    rec: pycolmap.Reconstruction, output: Path, image_dir: Path, overwrite: bool = False
) -> Path:
    """``output/transforms.json`` and ``output/sparse_pc.ply`` (points in nerfstudio's world)."""
    if output.exists() and not output.is_dir():
        raise GroupmatchError(f"{output} is a file: nerfstudio writes a folder, choose another")
    json_path, ply_path = output / "transforms.json", output / "sparse_pc.ply"
    _check_free([json_path, ply_path], overwrite)
    output.mkdir(parents=True, exist_ok=True)
    data = nerfstudio_transforms(rec, image_dir, output, ply_path.name)
    xyz, rgb = point_cloud(rec)
    write_ply(ply_path, xyz @ APPLIED_TRANSFORM[:, :3].T + APPLIED_TRANSFORM[:, 3], rgb)
    tmp = json_path.with_name(json_path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, json_path)
    return json_path


def export(
    out_dir: Path | str,
    fmt: str,
    output: Path | str,
    model: int = 0,
    image_dir: Path | str | None = None,
    overwrite: bool = False,
) -> Path:
    """Export OUT/sparse/<model> as ``fmt`` (one of FORMATS) to ``output``; returns what was
    written (the folder, the .ply file, or transforms.json)."""
    if fmt not in FORMATS:
        raise GroupmatchError(f"unknown export format {fmt!r}: use one of {', '.join(FORMATS)}")
    output = Path(output)
    rec = load_model(out_dir, model)
    images = image_dir_of(out_dir, image_dir) if fmt == "nerfstudio" else None
    if fmt == "colmap-text":
        return export_colmap_text(rec, output, overwrite)
    if fmt == "ply":
        return export_ply(rec, output, overwrite)
    return export_nerfstudio(rec, output, images, overwrite)
