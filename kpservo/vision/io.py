"""Reading RGB-D folders in the 7-Scenes / tsdf-fusion layout.

Layout (e.g. ``../shared/data/redkitchen-300-349``)::

    camera-intrinsics.txt        3×3 K (whitespace separated)
    camera-distortion.txt        the colour lens, one row (optional; none = pinhole), below
    frame-NNNNNN.color.jpg|png   RGB, 8 bit, raw (as the lens recorded it)
    frame-NNNNNN.depth.png       uint16 depth, ``raw × depth_scale`` = metres, 0 = no reading,
                                 registered to the raw colour grid, same size as the colour
    frame-NNNNNN.pose.txt        4×4 camera-to-world pose (optional)

``camera-distortion.txt`` is one row of whitespace-separated numbers in OpenCV's order,
optionally led by the model's name (``kpservo.lens.LENS_MODELS``):

    k1 k2 p1 p2 [k3 [k4 k5 k6]]                  Brown–Conrady: 4, 5 or 8 values
    brown_conrady k1 k2 p1 p2 [k3 [k4 k5 k6]]    the same, named
    fisheye k1 k2 k3 k4                          OpenCV's fisheye model: 4 values

Lines starting with ``#`` are comments. Every failure names the path and the reason.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import cv2
import numpy as np

from kpservo.lens import LENS_MODELS, Distortion
from kpservo.rgbd import Intrinsics, RGBDFrame, mm_to_depth

_FRAME_RE = re.compile(r"^frame-(\d+)\.color\.(jpg|jpeg|png)$")


def read_rgb(path: str | Path) -> np.ndarray:
    """-> (H, W, 3) uint8 RGB. Raises FileNotFoundError / ValueError with the path."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"colour image not found: {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"not a readable image: {path}")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def read_depth(path: str | Path, depth_scale: float = 1e-3) -> np.ndarray:
    """-> (H, W) float32 metres (``raw × depth_scale``; raw 0 stays 0 = no reading)."""
    path = Path(path)
    if not depth_scale > 0:
        raise ValueError(f"depth_scale must be positive, got {depth_scale}")
    if not path.is_file():
        raise FileNotFoundError(f"depth image not found: {path}")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"not a readable image: {path}")
    if raw.ndim != 2:
        raise ValueError(f"depth image must have one channel, got shape {raw.shape}: {path}")
    if raw.dtype not in (np.uint16, np.uint8, np.float32):
        raise ValueError(f"unsupported depth dtype {raw.dtype}: {path}")
    return mm_to_depth(raw, depth_scale)


def read_matrix(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """A whitespace-separated float matrix of the given shape -> float64 array."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"matrix file not found: {path}")
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"cannot parse {path}: {e}") from e
    if m.shape != shape:
        raise ValueError(f"expected a {shape} matrix in {path}, got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"non-finite entries in {path}")
    return m


def read_distortion(path: str | Path) -> Distortion:
    """A ``camera-distortion.txt`` (module docstring) -> Distortion. Raises FileNotFoundError /
    ValueError naming the path, the model and the count when the values do not fit."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"distortion file not found: {path}")
    rows = [
        line.split()
        for line in path.read_text(encoding="utf-8", errors="replace").splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if len(rows) != 1:
        raise ValueError(f"{path}: expected one row of distortion coefficients, got {len(rows)}")
    tokens = rows[0]
    model = "brown_conrady"
    if tokens and tokens[0].lower() in LENS_MODELS:
        model, tokens = tokens[0].lower(), tokens[1:]
    try:
        coeffs = tuple(float(t) for t in tokens)
    except ValueError as e:
        raise ValueError(
            f"{path}: not a number among the coefficients {tokens} (a leading model name must "
            f"be one of {LENS_MODELS})"
        ) from e
    sizes = {"brown_conrady": (4, 5, 8), "fisheye": (4,)}[model]
    if len(coeffs) not in sizes:
        raise ValueError(
            f"{path}: the {model} model takes {' or '.join(map(str, sizes))} coefficients "
            f"(OpenCV order), got {len(coeffs)}"
        )
    try:
        return Distortion(model, coeffs)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e


def check_intrinsics_fit(intr: Intrinsics, width: int, height: int, what: str) -> None:
    """Refuse intrinsics that do not belong to a ``width × height`` image: another size, or a
    principal point outside the image. ``what`` names the file (or field) in the message."""
    if (intr.width, intr.height) != (width, height):
        raise ValueError(
            f"{what}: intrinsics for {intr.width}x{intr.height}, but the image read is "
            f"{width}x{height}"
        )
    if not (-0.5 <= intr.cx <= width - 0.5 and -0.5 <= intr.cy <= height - 0.5):
        raise ValueError(
            f"{what}: principal point (cx, cy) = ({intr.cx:g}, {intr.cy:g}) lies outside the "
            f"{width}x{height} image"
        )


@dataclasses.dataclass(frozen=True)
class RGBDFolder:
    """An RGB-D sequence on disk; frames are read lazily.

    Attributes:
        root: the folder.
        ids: (T,) frame numbers in ascending order (the NNNNNN of the file names).
        intrinsics: colour camera intrinsics (image size from the first colour image; the lens
            from ``camera-distortion.txt`` when there is one).
        depth_scale: metres per raw depth unit.
        poses_c2w: (T, 4, 4) float64 camera-to-world poses, or None when the folder has none.
    """

    root: Path
    ids: tuple[int, ...]
    intrinsics: Intrinsics
    depth_scale: float
    poses_c2w: np.ndarray | None
    _color_ext: dict = dataclasses.field(repr=False, compare=False, default_factory=dict)

    def __len__(self) -> int:
        return len(self.ids)

    def _stem(self, frame_id: int) -> str:
        return f"frame-{frame_id:06d}"

    def color_path(self, frame_id: int) -> Path:
        return self.root / f"{self._stem(frame_id)}.color.{self._color_ext[frame_id]}"

    def depth_path(self, frame_id: int) -> Path:
        return self.root / f"{self._stem(frame_id)}.depth.png"

    def frame(self, k: int) -> RGBDFrame:
        """The k-th frame (0-based position in ``ids``); timestamp = position (s, nominal)."""
        if not 0 <= k < len(self.ids):
            raise IndexError(f"frame index {k} out of range for {len(self.ids)} frames")
        fid = self.ids[k]
        rgb = read_rgb(self.color_path(fid))
        depth = read_depth(self.depth_path(fid), self.depth_scale)
        h, w = rgb.shape[:2]
        if (w, h) != (self.intrinsics.width, self.intrinsics.height):
            raise ValueError(
                f"{self.color_path(fid)}: {w}x{h}, but the folder's intrinsics are for "
                f"{self.intrinsics.width}x{self.intrinsics.height} (its first colour image)"
            )
        if depth.shape != rgb.shape[:2]:
            raise ValueError(
                f"{self.depth_path(fid)}: depth {depth.shape[1]}x{depth.shape[0]} differs from "
                f"the colour image's {w}x{h} (frame {fid})"
            )
        return RGBDFrame(rgb, depth, self.intrinsics, timestamp=float(k), index=k)

    def relative_pose(self, k: int, s: int = 0) -> np.ndarray:
        """(4, 4) pose mapping camera-s points to camera-k points: ``inv(pose_k) @ pose_s``."""
        if self.poses_c2w is None:
            raise ValueError(f"no pose files in {self.root}")
        return np.linalg.inv(self.poses_c2w[k]) @ self.poses_c2w[s]


def read_rgbd_folder(
    root: str | Path,
    *,
    depth_scale: float = 1e-3,
    first: int | None = None,
    last: int | None = None,
    stride: int = 1,
    require_poses: bool = False,
) -> RGBDFolder:
    """Index an RGB-D folder.

    Args:
        root: folder in the layout above.
        depth_scale: metres per raw depth unit (7-Scenes: 1e-3, millimetres).
        first, last: keep frame numbers in ``[first, last]`` (inclusive; None = no bound).
        stride: keep every ``stride``-th of the remaining frames.
        require_poses: raise when a pose file is missing (else poses are None if any is).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"RGB-D folder not found: {root}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    ext: dict[int, str] = {}
    for p in root.iterdir():
        m = _FRAME_RE.match(p.name)
        if m:
            ext[int(m.group(1))] = m.group(2)
    ids = sorted(
        i
        for i in ext
        if (first is None or i >= first)
        and (last is None or i <= last)
        and (root / f"frame-{i:06d}.depth.png").is_file()
    )
    ids = ids[::stride]
    if len(ids) == 0:
        raise ValueError(
            f"no frames (frame-NNNNNN.color.jpg + .depth.png) in {root} "
            f"within first={first}, last={last}"
        )
    K = read_matrix(root / "camera-intrinsics.txt", (3, 3))
    dist_path = root / "camera-distortion.txt"
    dist = read_distortion(dist_path) if dist_path.exists() else None
    first_rgb = read_rgb(root / f"frame-{ids[0]:06d}.color.{ext[ids[0]]}")
    h, w = first_rgb.shape[:2]
    try:
        intr = Intrinsics.from_K(K, w, h, dist)
    except ValueError as e:
        raise ValueError(f"{root / 'camera-intrinsics.txt'}: {e}") from e
    check_intrinsics_fit(intr, w, h, str(root / "camera-intrinsics.txt"))
    pose_paths = [root / f"frame-{i:06d}.pose.txt" for i in ids]
    missing = [p for p in pose_paths if not p.is_file()]
    if missing and require_poses:
        raise FileNotFoundError(f"{len(missing)} pose files missing, e.g. {missing[0]}")
    poses = None if missing else np.stack([read_matrix(p, (4, 4)) for p in pose_paths])
    return RGBDFolder(root, tuple(ids), intr, float(depth_scale), poses, ext)
