"""Image regions of the body in I_0: its eroded silhouette, seeds inside it, a hull fallback.

OpenCV is imported inside each function (deferred until a mask is actually computed).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kpservo.vision.motion import background_median, motion_masks


def grid_seeds(
    image: np.ndarray, mask: np.ndarray, spacing_px: int, min_eig_rel: float = 1e-3
) -> np.ndarray:
    """(N, 2) float32 grid points inside ``mask`` whose 7×7 structure tensor has a minimum
    eigenvalue above ``min_eig_rel`` × the image's largest (Shi–Tomasi's trackability test)."""
    import cv2

    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    eig = cv2.cornerMinEigenVal(gray, 7)
    ys, xs = np.mgrid[0 : gray.shape[0] : spacing_px, 0 : gray.shape[1] : spacing_px]
    keep = mask[ys, xs] & (eig[ys, xs] > min_eig_rel * float(eig.max()))
    return np.stack([xs[keep], ys[keep]], axis=1).astype(np.float32)


def silhouette_interior(images: Sequence[np.ndarray], margin_px: int) -> np.ndarray:
    """(H, W) bool: the body's silhouette in the first image (motion mask against the temporal
    median background, holes filled), eroded by ``margin_px``."""
    import cv2

    arr = np.asarray(images)
    m0 = motion_masks(arr[:1], background=background_median(arr))[0].astype(np.uint8)
    contours, _ = cv2.findContours(m0, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    filled = np.zeros_like(m0)
    cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1, 2 * margin_px + 1))
    return cv2.erode(filled, k).astype(bool)


def hull_body_mask(image: np.ndarray, uv: np.ndarray, dilate_px: int = 12) -> np.ndarray:
    """The body's region in I_0: convex hull of its moving keypoints, dilated."""
    import cv2

    h, w = image.shape[:2]
    mask = np.zeros((h, w), np.uint8)
    if uv.shape[0] >= 3:
        hull = cv2.convexHull(np.round(uv).astype(np.int32).reshape(-1, 1, 2))
        cv2.fillConvexPoly(mask, hull, 1)
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
        mask = cv2.dilate(mask, k)
    return mask.astype(bool)
