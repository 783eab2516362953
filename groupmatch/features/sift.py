"""SIFT keypoints (OpenCV) with RootSIFT descriptors."""

from __future__ import annotations

import cv2
import numpy as np

from ..config import DEFAULT_MAX_KEYPOINTS

default_conf = {
    "max_keypoints": DEFAULT_MAX_KEYPOINTS["sift"],
    "resize_max": 1600,
    "contrast_threshold": 0.02,
}


class SIFT:
    """Callable extractor: grayscale uint8 (H, W) -> features in that image's pixels."""

    grayscale = True

    def __init__(self, conf: dict | None = None, device=None):
        self.conf = {**default_conf, **(conf or {})}
        # OpenCV divides the contrast threshold by the 3 layers per octave, as COLMAP does with
        # its peak threshold; precise upscaling removes OpenCV's quarter-pixel localisation bias.
        self.sift = cv2.SIFT_create(
            contrastThreshold=self.conf["contrast_threshold"], enable_precise_upscale=True
        )

    def __call__(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """Returns ``keypoints`` (N, 2) in COLMAP's convention (OpenCV's + 0.5), ``descriptors``
        (N, 128) RootSIFT, ``scores`` (N,) the detector response, ``scales`` and ``orientations``
        (radians)."""
        kps = self.sift.detect(image, None)
        max_kp = self.conf["max_keypoints"]
        if max_kp and len(kps) > max_kp:
            # keep the strongest responses; stable sort keeps the detector's order on ties
            order = np.argsort([-kp.response for kp in kps], kind="stable")[:max_kp]
            kps = [kps[i] for i in order]
        if kps:
            kps, desc = self.sift.compute(image, kps)
        if not kps or desc is None:
            return {
                "keypoints": np.zeros((0, 2), np.float32),
                "descriptors": np.zeros((0, 128), np.float32),
                "scores": np.zeros(0, np.float32),
                "scales": np.zeros(0, np.float32),
                "orientations": np.zeros(0, np.float32),
            }
        desc = desc.astype(np.float32)
        desc /= np.abs(desc).sum(1, keepdims=True) + 1e-8
        desc = np.sqrt(desc)
        return {
            "keypoints": np.array([kp.pt for kp in kps], np.float32) + 0.5,
            "descriptors": desc,
            "scores": np.array([kp.response for kp in kps], np.float32),
            "scales": np.array([kp.size for kp in kps], np.float32),
            "orientations": np.deg2rad(np.array([kp.angle for kp in kps], np.float32)),
        }
