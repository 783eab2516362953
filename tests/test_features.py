import logging

import cv2
import numpy as np
import pytest

from groupmatch.errors import GroupmatchError
from groupmatch.features import extract, extract_image, make_extractor
from groupmatch.io import list_feature_names, read_features


def _blob_image(cx: int, cy: int, size=(96, 128), sigma=3.0) -> np.ndarray:
    yy, xx = np.mgrid[: size[0], : size[1]]
    blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma**2))
    return (40 + 200 * blob).astype(np.uint8)


def test_sift_keypoints_use_colmap_pixel_centres():
    # a blob centred on pixel (col 50, row 40) lies at (50.5, 40.5) in COLMAP's convention
    sift = make_extractor({"type": "sift", "max_keypoints": 10})
    feats = sift(_blob_image(50, 40))
    d = np.linalg.norm(feats["keypoints"] - [50.5, 40.5], axis=1)
    assert d.min() < 0.15
    assert feats["descriptors"].shape[1] == 128
    # RootSIFT: unit L2 norm and non-negative
    np.testing.assert_allclose(np.linalg.norm(feats["descriptors"], axis=1), 1, atol=1e-4)
    assert (feats["descriptors"] >= 0).all()


def test_resize_maps_keypoints_back_to_original_pixels():
    sift = make_extractor({"type": "sift", "max_keypoints": 10})
    big = cv2.resize(_blob_image(50, 40, sigma=3.0), (256, 192), interpolation=cv2.INTER_LINEAR)
    feats = extract_image(sift, big, resize=128)
    # pixel (50, 40) of the small image covers [100, 102) x [80, 82) of the big one
    assert np.linalg.norm(feats["keypoints"] - [101.0, 81.0], axis=1).min() < 0.4
    assert list(feats["image_size"]) == [256, 192]


def test_sift_max_keypoints_keeps_strongest(fountain):
    image = cv2.imread(str(fountain / "images" / "0000.jpg"), cv2.IMREAD_GRAYSCALE)
    image = cv2.resize(image, (512, 341))
    all_feats = make_extractor({"type": "sift", "max_keypoints": 0})(image)
    top = make_extractor({"type": "sift", "max_keypoints": 100})(image)
    assert len(top["keypoints"]) == 100 < len(all_feats["keypoints"])
    assert top["scores"].min() >= np.sort(all_feats["scores"])[-100] - 1e-6


def test_disk_pretrained_features(fountain):
    image = cv2.cvtColor(cv2.imread(str(fountain / "images" / "0000.jpg")), cv2.COLOR_BGR2RGB)
    disk = make_extractor({"type": "disk", "max_keypoints": 512}, device="cpu")
    feats = extract_image(disk, image, resize=512)
    assert feats["keypoints"].shape == (512, 2)
    assert feats["descriptors"].shape == (512, 128)
    np.testing.assert_allclose(np.linalg.norm(feats["descriptors"], axis=1), 1, atol=1e-3)
    kp = feats["keypoints"]
    assert (kp >= 0).all() and (kp[:, 0] <= 1536).all() and (kp[:, 1] <= 1024).all()
    # spread over the image, not a single corner
    assert kp[:, 0].std() > 200 and kp[:, 1].std() > 100


def test_extract_skips_done_and_unreadable(tmp_path, caplog):
    images = tmp_path / "images"
    (images / "sub dir").mkdir(parents=True)
    cv2.imwrite(str(images / "a.png"), _blob_image(50, 40))
    cv2.imwrite(str(images / "sub dir" / "b.png"), _blob_image(30, 20))
    (images / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    path = tmp_path / "features.h5"
    conf = {"type": "sift", "max_keypoints": 50}
    with caplog.at_level(logging.WARNING, logger="groupmatch"):
        _, names, skipped = extract(images, path, conf, progress=False)
    assert names == ["a.png", "sub dir/b.png"]
    assert [n for n, _ in skipped] == ["broken.jpg"]
    assert "broken.jpg" in caplog.text
    assert list_feature_names(path) == ["a.png", "sub dir/b.png"]
    before = read_features(path, "a.png")["keypoints"]
    stamp = path.stat().st_mtime_ns
    _, names, _ = extract(images, path, conf, names=["a.png", "sub dir/b.png"], progress=False)
    assert path.stat().st_mtime_ns == stamp  # nothing to do, file untouched
    np.testing.assert_array_equal(read_features(path, "a.png")["keypoints"], before)


def test_unknown_extractor():
    with pytest.raises(GroupmatchError, match="unknown feature type 'orb'"):
        make_extractor({"type": "orb"})
