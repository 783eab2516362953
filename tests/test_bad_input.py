"""Messy photo folders: what is read, what is skipped (with a warning), what is an error."""

import logging
import zlib

import cv2
import numpy as np
import pytest

from groupmatch.errors import GroupmatchError
from groupmatch.features import extract
from groupmatch.images import list_images, read_image
from groupmatch.models.weights import load_state_dict


def _texture(h=120, w=160, seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8), (w, h))
    return cv2.GaussianBlur(img, (3, 3), 0)


def test_image_formats_read_as_rgb(tmp_path):
    rgb = _texture()
    cv2.imwrite(str(tmp_path / "gray.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    cv2.imwrite(
        str(tmp_path / "rgba.png"), np.dstack([rgb[..., ::-1], np.full(rgb.shape[:2], 7, np.uint8)])
    )
    cv2.imwrite(str(tmp_path / "deep.png"), rgb[..., ::-1].astype(np.uint16) * 257)
    for name in ("gray.png", "rgba.png", "deep.png"):
        image = read_image(tmp_path / name)
        assert image.shape == (120, 160, 3) and image.dtype == np.uint8, name
    np.testing.assert_array_equal(read_image(tmp_path / "deep.png"), rgb)
    np.testing.assert_array_equal(read_image(tmp_path / "rgba.png"), rgb)


def _palette_png(indices: np.ndarray, palette: np.ndarray) -> bytes:
    """A colour-type-3 (palette) PNG written by hand: OpenCV only writes RGB/gray PNGs."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")
        )

    h, w = indices.shape
    raw = b"".join(b"\x00" + row.astype(np.uint8).tobytes() for row in indices)
    header = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 3, 0, 0, 0])
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"PLTE", palette.astype(np.uint8).tobytes())
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )


def test_palette_png(tmp_path):
    rng = np.random.default_rng(0)
    palette = rng.integers(0, 255, (16, 3))
    indices = rng.integers(0, 16, (80, 96))
    (tmp_path / "p.png").write_bytes(_palette_png(indices, palette))
    np.testing.assert_array_equal(read_image(tmp_path / "p.png"), palette[indices])


def test_exif_orientation_is_applied(tmp_path):
    # a JPEG whose EXIF says "rotate 90 CW" (orientation 6): stored 160x120, shown 120x160
    rgb = _texture()
    ok, buf = cv2.imencode(".jpg", rgb[..., ::-1])
    assert ok
    exif = (
        b"Exif\x00\x00II*\x00\x08\x00\x00\x00\x01\x00\x12\x01\x03\x00\x01\x00\x00\x00\x06\x00"
        b"\x00\x00\x00\x00\x00\x00"
    )
    app1 = b"\xff\xe1" + (len(exif) + 2).to_bytes(2, "big") + exif
    data = buf.tobytes()
    (tmp_path / "rotated.jpg").write_bytes(data[:2] + app1 + data[2:])
    assert read_image(tmp_path / "rotated.jpg").shape == (160, 120, 3)


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", "cannot decode"),
        (b"hello, not an image", "cannot decode"),
    ],
)
def test_unreadable_files(tmp_path, content, message):
    (tmp_path / "x.jpg").write_bytes(content)
    with pytest.raises(GroupmatchError, match=message):
        read_image(tmp_path / "x.jpg")


def test_tiny_image_is_an_error_naming_the_file(tmp_path):
    cv2.imwrite(str(tmp_path / "tiny.png"), _texture(40, 50))
    with pytest.raises(GroupmatchError, match=r"tiny.png is 50x40 px, too small"):
        read_image(tmp_path / "tiny.png")


def test_listing_follows_folder_links_once_and_skips_hidden(tmp_path):
    images, elsewhere = tmp_path / "images", tmp_path / "elsewhere"
    (images / ".thumbnails").mkdir(parents=True)
    elsewhere.mkdir()
    for path in (images / "a.png", elsewhere / "b.png", images / ".thumbnails" / "c.png"):
        cv2.imwrite(str(path), _texture(seed=1))
    (images / "linked").symlink_to(elsewhere, target_is_directory=True)
    (elsewhere / "loop").symlink_to(elsewhere, target_is_directory=True)  # walked once
    assert list_images(images) == ["a.png", "linked/b.png"]


def test_heic_and_raw_photos_are_said_not_skipped_in_silence(tmp_path, caplog):
    images = tmp_path / "images"
    (images / "day2").mkdir(parents=True)
    (images / "IMG_0001.HEIC").write_bytes(b"not read")
    (images / "day2" / "DSC_0002.NEF").write_bytes(b"not read")
    fix = "convert them to JPEG first (e.g. magick mogrify -format jpg *.heic)"
    with pytest.raises(GroupmatchError) as err:
        list_images(images)
    assert str(err.value) == (
        f"no readable images in {images}: it holds 2 photo(s) in a format OpenCV cannot read "
        f"(.heic, .nef: HEIC or camera RAW), e.g. IMG_0001.HEIC: {fix}"
    )
    cv2.imwrite(str(images / "a.png"), _texture(seed=1))
    with caplog.at_level(logging.WARNING, logger="groupmatch"):
        assert list_images(images) == ["a.png"]
    assert caplog.messages == [
        "left out 2 photo(s) in a format OpenCV cannot read (.heic, .nef: HEIC or camera RAW), "
        f"e.g. IMG_0001.HEIC: {fix} to include them"
    ]


def test_messy_folder_is_extracted_with_warnings(tmp_path, caplog):
    images = tmp_path / "images"
    (images / "nested" / "deeper").mkdir(parents=True)
    cv2.imwrite(str(images / "a photo.png"), _texture(seed=1)[..., ::-1])
    cv2.imwrite(str(images / "nested" / "ünïcødé.png"), _texture(seed=2)[..., ::-1])
    cv2.imwrite(str(images / "nested" / "deeper" / "c.png"), _texture(seed=3)[..., ::-1])
    (images / "copy.png").write_bytes((images / "a photo.png").read_bytes())
    good = (images / "nested" / "deeper" / "c.png").read_bytes()
    (images / "truncated.png").write_bytes(good[: len(good) // 3])
    (images / "notes.txt").write_text("not an image")
    cv2.imwrite(str(images / "tiny.png"), _texture(20, 30))
    cv2.imwrite(str(images / "flat.png"), np.full((120, 160, 3), 128, np.uint8))
    assert "notes.txt" not in list_images(images)
    with caplog.at_level(logging.WARNING, logger="groupmatch"):
        _, names, skipped = extract(images, tmp_path / "f.h5", {"type": "sift"}, progress=False)
    assert names == ["a photo.png", "flat.png", "nested/deeper/c.png", "nested/ünïcødé.png"]
    assert [n for n, _ in skipped] == ["copy.png", "tiny.png", "truncated.png"]
    reasons = dict(skipped)
    assert "identical to a photo.png" in reasons["copy.png"]
    assert "too small" in reasons["tiny.png"]
    assert "copy.png" in caplog.text and "truncated.png" in caplog.text
    assert caplog.messages[-1].startswith("skipped 3 images: ")


@pytest.mark.parametrize("content", [b"", b"garbage" * 100])
def test_corrupt_weights(tmp_path, content):
    path = tmp_path / "w.pt"
    path.write_bytes(content)
    with pytest.raises(GroupmatchError, match=r"w.pt cannot be read .*: replace it"):
        load_state_dict(path)
    with pytest.raises(GroupmatchError, match="does not exist"):
        load_state_dict(tmp_path / "missing.pt")


def test_huge_image_is_resized_for_extraction(tmp_path):
    rng = np.random.default_rng(5)
    wide = cv2.resize(rng.integers(0, 255, (12, 1025, 3), dtype=np.uint8), (8200, 96))
    cv2.imwrite(str(tmp_path / "wide.png"), wide)
    _, names, skipped = extract(
        tmp_path, tmp_path / "f.h5", {"type": "sift", "resize_max": 1600}, progress=False
    )
    assert names == ["wide.png"] and skipped == []
    from groupmatch.io import read_features

    feats = read_features(tmp_path / "f.h5", "wide.png")
    assert list(feats["image_size"]) == [8200, 96]
    assert len(feats["keypoints"]) > 0
    assert feats["keypoints"][:, 0].max() > 4000  # keypoints in original pixels, not resized
