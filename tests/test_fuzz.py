"""Fuzzing the two readers of user files: images and configs. Every input either reads or gives
a GroupmatchError (the documented one-line error); nothing else escapes. A fixed number of
seeded inputs, so every machine runs the same cases."""

import random
import struct
import zlib

import cv2
import numpy as np
import pytest

from groupmatch.config import load_config
from groupmatch.errors import GroupmatchError
from groupmatch.images import read_image

N_IMAGES = 3000
N_CONFIGS = 1500


def _seed_images() -> list[bytes]:
    rng = np.random.default_rng(0)
    img = cv2.resize(rng.integers(0, 255, (12, 16, 3), dtype=np.uint8), (128, 96))
    return [cv2.imencode(ext, img)[1].tobytes() for ext in (".png", ".jpg", ".bmp", ".tiff")]


def _mutate(data: bytes, rnd: random.Random) -> bytes:
    buf = bytearray(data)
    for _ in range(rnd.randint(1, 12)):
        op = rnd.random()
        pos = rnd.randrange(len(buf)) if buf else 0
        if op < 0.5 and buf:
            buf[pos] = rnd.randrange(256)
        elif op < 0.7:
            buf[pos:pos] = bytes(rnd.randrange(256) for _ in range(rnd.randint(1, 8)))
        elif op < 0.9 and buf:
            del buf[pos : pos + rnd.randint(1, 64)]
        else:
            buf = buf[: rnd.randrange(len(buf) + 1)]
    return bytes(buf)


def test_image_reader_on_random_and_mutated_bytes(tmp_path):
    rnd = random.Random(0)
    seeds = _seed_images()
    path = tmp_path / "fuzz.png"
    outcomes = {"read": 0, "error": 0}
    for n in range(N_IMAGES):
        if n % 5 == 0:
            data = bytes(rnd.randrange(256) for _ in range(rnd.randint(0, 2000)))
        else:
            data = _mutate(rnd.choice(seeds), rnd)
        path.write_bytes(data)
        try:
            image = read_image(path)
        except GroupmatchError as exc:
            assert str(path) in str(exc) and "\n" not in str(exc)
            outcomes["error"] += 1
        else:
            assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
            outcomes["read"] += 1
    assert outcomes["error"] > 0 and outcomes["read"] > 0, outcomes


YAML_PIECES = [
    "features:",
    "  type: sift",
    "  type: 3",
    "  max_keypoints: -1",
    "  max_keypoints: [1, 2]",
    "matcher:",
    "  type: comatcher",
    "  weights: null",
    "seed: 1.5",
    "seed: '1'",
    "device: tpu",
    "pairs: {mode: file}",
    "grouping:",
    "  theta_min: .nan",
    "  max_size: 4",
    "camera: 7",
    "- x",
    "? a",
    "&a b: *a",
    "!!python/object:os.system {}",
    "{",
    "]",
    "'",
    '"',
    "\t",
    "key: value",
    "mapping: {mapper: global}",
    "verification: {max_error: 1e400}",
    "image_list: ~",
]


def _png_with_size(width: int, height: int) -> bytes:
    """A small valid PNG whose header then claims width x height (CRC fixed, pixels not)."""
    data = bytearray(cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    return bytes(data)


@pytest.mark.parametrize("size", [(100, 2**31 - 1), (2**31 - 1, 100), (1 << 16, 1 << 16)])
def test_image_header_claiming_a_huge_size_is_a_clear_error(tmp_path, size):
    path = tmp_path / "huge.png"
    path.write_bytes(_png_with_size(*size))
    with pytest.raises(GroupmatchError, match="cannot decode .*huge.png"):
        read_image(path)


def test_config_loader_on_random_documents(tmp_path):
    rnd = random.Random(1)
    path = tmp_path / "c.yaml"
    loaded = 0
    for _ in range(N_CONFIGS):
        lines = [rnd.choice(YAML_PIECES) for _ in range(rnd.randint(0, 8))]
        text = "\n".join(lines)
        if rnd.random() < 0.2:
            text = "".join(chr(rnd.randrange(1, 300)) for _ in range(rnd.randint(0, 80)))
        path.write_text(text, encoding="utf-8")
        try:
            load_config(path)
            loaded += 1
        except GroupmatchError as exc:
            assert "\n" not in str(exc)
    assert loaded > 0


@pytest.mark.parametrize("text", ["!!python/object/apply:os.system ['echo pwned']\n"])
def test_config_never_executes_tags(tmp_path, text):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(GroupmatchError, match="not valid YAML"):
        load_config(path)


N_OVERLAPS = 300


def test_overlap_loader_on_odd_arrays_and_bytes(tmp_path):
    """``--overlap`` files: arrays of every dtype (complex, objects, strings, records) and mutated
    .npy bytes either load as real numbers or give a one-line error; no warning, no unpickling."""
    import io
    import pickle
    import warnings

    from groupmatch.grouping import load_overlap

    rnd = random.Random(2)
    rng = np.random.default_rng(2)
    arrays = [
        rng.random((3, 3)).astype(np.float32),
        np.eye(4, dtype=np.int64),
        np.eye(2, dtype=bool),
        np.eye(3) * (1 + 2j),
        np.array([[None, 1], [2, "x"]], dtype=object),
        np.array(["a", "b"]),
        np.zeros(2, dtype=[("x", "f4"), ("y", "i4")]),
    ]
    seeds = []
    for arr in arrays:
        buf = io.BytesIO()
        np.save(buf, arr, allow_pickle=True)
        seeds.append(buf.getvalue())
    seeds.append(pickle.dumps([[1.0, 0.0], [0.0, 1.0]]))
    path = tmp_path / "o.npy"
    outcomes = {"read": 0, "error": 0}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for n in range(N_OVERLAPS):
            data = seeds[n % len(seeds)] if n < len(seeds) else _mutate(rnd.choice(seeds), rnd)
            path.write_bytes(data)
            try:
                arr = load_overlap(path)
            except GroupmatchError as exc:
                assert str(path) in str(exc) and "\n" not in str(exc)
                outcomes["error"] += 1
            else:
                assert arr.dtype.kind in "biuf"
                outcomes["read"] += 1
    assert outcomes["error"] > 0 and outcomes["read"] > 0, outcomes
