"""The camera at pixel level: projection, back-projection, depth sampling, registration.

The frame types (``Intrinsics``, ``RGBDFrame``, ``SourceTimeout``) live in ``kpservo.rgbd``,
the lens model in ``kpservo.lens``. Pixels here are raw (as the camera records them, through
its lens); the depth image is registered to the raw colour grid, so depth is read at the raw
pixel and the 3-D point is the undistorted ray times that depth. Without distortion this is
the pinhole, bit for bit.

Camera frame is OpenCV's: x right, y down, z forward. Pixels ``(u, v)`` = (column, row) with
pixel centres at integers. Depth is float32 metres; 0 or NaN means no reading.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from kpservo.geometry.pinhole import back_project_points, project_points
from kpservo.rgbd import Intrinsics, RGBDFrame


def project(points: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """points: (N, 3) metres, camera frame -> (N, 2) raw pixels (u, v), through the lens of
    ``intr`` (none: the pinhole). z must be > 0."""
    points = np.asarray(points, dtype=np.float64)
    uv = project_points(points, intr.fx, intr.fy, intr.cx, intr.cy)
    return uv if intr.is_pinhole else intr.distort_points(uv)


def back_project(
    uv: np.ndarray, depth: np.ndarray, intr: Intrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """uv: (N, 2) raw pixels, depth: (N,) metres (z, read at those raw pixels) -> (points
    (N, 3) float32, valid (N,) bool): the undistorted ray of each pixel scaled to z.

    Invalid where depth is 0, NaN, inf or negative, or where the lens has no ray for the
    pixel; invalid points are returned as 0.
    """
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth, dtype=np.float64)
    if not intr.is_pinhole:
        uv = intr.undistort_points(uv)
    valid = np.isfinite(z) & (z > 0) & np.all(np.isfinite(uv), axis=1)
    zs = np.where(valid, z, 0.0)
    u = np.where(valid, uv[:, 0], 0.0)
    v = np.where(valid, uv[:, 1], 0.0)
    P = back_project_points(np.stack([u, v], axis=1), zs, intr.fx, intr.fy, intr.cx, intr.cy)
    return P.astype(np.float32), valid


# --------------------------------------------------------------------------------------------
# Depth sampling at (sub-pixel) keypoints
# --------------------------------------------------------------------------------------------

DEPTH_METHODS = ("nearest", "bilinear", "median")


def valid_depth(z: np.ndarray, min_depth: float = 0.0, max_depth: float = np.inf) -> np.ndarray:
    """Boolean mask of usable readings: finite and ``min_depth < z <= max_depth`` (metres)."""
    z = np.asarray(z)
    with np.errstate(invalid="ignore"):
        return np.isfinite(z) & (z > max(min_depth, 0.0)) & (z <= max_depth)


def sample_depth(
    depth: np.ndarray,
    uv: np.ndarray,
    *,
    method: str = "nearest",
    window: int = 5,
    min_depth: float = 0.0,
    max_depth: float = np.inf,
    edge_threshold: float | None = None,
    min_valid_fraction: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth at keypoints, with a validity mask.

    Args:
        depth: (H, W) float metres; 0, NaN, inf, ``<= min_depth`` or ``> max_depth`` = no reading.
        uv: (N, 2) pixels (u = column, v = row), pixel centres at integers.
        method: ``"nearest"`` (the pixel that contains uv), ``"bilinear"`` (the four
            neighbours, all of which must be valid), or ``"median"`` (median of the valid depths
            in a ``window × window`` patch centred on the nearest pixel).
        window: odd patch size for ``"median"``, pixels.
        min_depth, max_depth: usable range, metres.
        edge_threshold: straddle rejection, relative: a sample whose neighbourhood (the four
            bilinear neighbours, or the valid depths of the median window) spans more than
            ``edge_threshold × z`` is rejected, since it lies across a depth discontinuity where
            any single value may belong to the wrong surface. None disables the test (it never
            applies to ``"nearest"``, which has no neighbourhood).
        min_valid_fraction: ``"median"`` only: reject when fewer than this fraction of the
            window's pixels hold a reading (holes and edges of the depth map).

    Returns:
        z: (N,) float32 metres, 0 where invalid.
        valid: (N,) bool. False outside the image, at non-finite uv, on missing readings and
            on rejected straddles.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be (N, 2), got {uv.shape}")
    if method not in DEPTH_METHODS:
        raise ValueError(f"unknown depth sampling method {method!r}; use one of {DEPTH_METHODS}")
    if method == "median" and (window < 1 or window % 2 == 0):
        raise ValueError(f"window must be a positive odd number, got {window}")
    if edge_threshold is not None and not edge_threshold > 0:
        raise ValueError(f"edge_threshold must be positive or None, got {edge_threshold}")
    h, w = depth.shape
    n = uv.shape[0]
    z_out = np.zeros(n, dtype=np.float32)
    if n == 0:
        return z_out, np.zeros(0, bool)
    ok = np.all(np.isfinite(uv), axis=1)
    u = np.where(ok, uv[:, 0], -1e9)
    v = np.where(ok, uv[:, 1], -1e9)
    # Pixel (i, j) covers [j - 0.5, j + 0.5) x [i - 0.5, i + 0.5): inside the image means
    # -0.5 <= u < W - 0.5.
    ok &= (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)

    # Only the pixels the keypoints read are gathered, converted and tested: converting and
    # testing the whole (H, W) image first cost ~1 ms at 640×400 for 300 keypoints.
    def at(i, j):
        """Depth (float64) and usability at integer pixels (i, j) of any (same) shape."""
        d = depth[i, j].astype(np.float64)
        return d, valid_depth(d, min_depth, max_depth)

    if method == "nearest":
        j = np.clip(np.floor(u + 0.5).astype(np.int64), 0, w - 1)
        i = np.clip(np.floor(v + 0.5).astype(np.int64), 0, h - 1)
        z, g = at(i, j)
        ok &= g
    elif method == "bilinear":
        uc = np.clip(u, 0.0, w - 1.0)
        vc = np.clip(v, 0.0, h - 1.0)
        j0 = np.clip(np.floor(uc).astype(np.int64), 0, max(w - 2, 0))
        i0 = np.clip(np.floor(vc).astype(np.int64), 0, max(h - 2, 0))
        j1 = np.minimum(j0 + 1, w - 1)
        i1 = np.minimum(i0 + 1, h - 1)
        a = np.clip(uc - j0, 0.0, 1.0)
        b = np.clip(vc - i0, 0.0, 1.0)
        corners, cgood = at(np.stack([i0, i0, i1, i1], axis=1), np.stack([j0, j1, j0, j1], axis=1))
        ok &= np.all(cgood, axis=1)
        corners = np.where(cgood, corners, 0.0)
        wts = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b], axis=1)
        z = np.sum(wts * corners, axis=1)
        if edge_threshold is not None:
            spread = corners.max(axis=1) - corners.min(axis=1)
            ok &= spread <= edge_threshold * z
    else:
        r = window // 2
        jc = np.clip(np.floor(u + 0.5).astype(np.int64), 0, w - 1)
        ic = np.clip(np.floor(v + 0.5).astype(np.int64), 0, h - 1)
        off = np.arange(-r, r + 1)
        ii = ic[:, None, None] + off[None, :, None]  # (N, win, 1)
        jj = jc[:, None, None] + off[None, None, :]  # (N, 1, win)
        inside = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w)
        patch, pgood = at(np.clip(ii, 0, h - 1), np.clip(jj, 0, w - 1))
        patch, pgood = patch.reshape(n, -1), (pgood & inside).reshape(n, -1)
        count = pgood.sum(axis=1)
        ok &= count / pgood.shape[1] >= min_valid_fraction
        ok &= count > 0
        # The median of each row's valid readings, as np.nanmedian computes it (the middle
        # one, or the mean of the middle two) but ~10× faster: unusable readings sort last.
        srt = np.sort(np.where(pgood, patch, np.inf), axis=1)
        rows = np.arange(n)
        lo = srt[rows, np.maximum(count - 1, 0) // 2]
        hi = srt[rows, count // 2]
        z = np.where(count > 0, (lo + hi) / 2, np.nan)
        if edge_threshold is not None:
            top = srt[rows, np.maximum(count - 1, 0)]
            with np.errstate(invalid="ignore"):  # inf − inf on rows without a reading
                spread = np.where(count > 0, top - srt[:, 0], np.nan)
                ok &= spread <= edge_threshold * z
        z = np.where(ok, z, 0.0)

    ok &= np.isfinite(z) & (z > 0)
    z_out[ok] = z[ok]
    return z_out, ok


def frame_points(
    frame: RGBDFrame, uv: np.ndarray, **sample_kwargs
) -> tuple[np.ndarray, np.ndarray]:
    """3-D points at keypoints of one RGB-D frame.

    uv: (N, 2) raw pixels; depth is read there (``sample_kwargs`` go to :func:`sample_depth`)
    and the point is the undistorted ray times it (:func:`back_project`).
    Returns (points (N, 3) float32 metres in the camera frame, valid (N,) bool); invalid
    points are 0.
    """
    z, ok = sample_depth(frame.depth, uv, **sample_kwargs)
    pts, ok2 = back_project(uv, z, frame.intrinsics)
    ok = ok & ok2
    pts[~ok] = 0.0
    return pts, ok


# --------------------------------------------------------------------------------------------
# Colour/depth registration (for sensors whose depth is not aligned to colour)
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DepthRegistration:
    """Map from depth pixels (u_d, v_d) at depth z to colour pixels, about the principal point c:

        u_c = s · (u_d − c_x) + c_x + du − s · f_x · b_x / z,   likewise v with (dv, f_y, b_y).

    It models an unregistered RGB-D pair (Kinect v1, 7-Scenes) whose colour camera has a
    different focal length (ratio s = f_colour / f_depth), a small principal-point offset and
    its centre at b = (b_x, b_y, 0) in the depth camera's frame (same orientation). With b = 0
    (the default) it is a similarity, and the baseline's parallax (f·b/z, a few pixels over the
    working range) is absorbed in (du, dv) at the scene's typical depth. The identity is s = 1,
    du = dv = 0, b = 0.

    Attributes:
        scale: s (dimensionless). du, dv: pixels. bx, by: metres.
    """

    scale: float = 1.0
    du: float = 0.0
    dv: float = 0.0
    bx: float = 0.0
    by: float = 0.0

    def __post_init__(self) -> None:
        if not self.scale > 0:
            raise ValueError(f"registration scale must be positive, got {self.scale}")
        if not (np.isfinite(self.bx) and np.isfinite(self.by)):
            raise ValueError(f"registration baseline must be finite, got {self.bx}, {self.by}")

    @property
    def is_identity(self) -> bool:
        return self.is_similarity and self.scale == 1.0 and self.du == 0.0 and self.dv == 0.0

    @property
    def is_similarity(self) -> bool:
        """No parallax term (b = 0): the map does not depend on depth."""
        return self.bx == 0.0 and self.by == 0.0

    @property
    def colour_centre(self) -> np.ndarray:
        """(3,) b: the colour camera's centre in the depth camera's frame, metres."""
        return np.array([self.bx, self.by, 0.0])

    def colour_intrinsics(self, depth_intr: Intrinsics) -> Intrinsics:
        """Intrinsics of the colour image implied by the depth camera's and this map."""
        return Intrinsics(
            depth_intr.fx * self.scale,
            depth_intr.fy * self.scale,
            depth_intr.cx + self.du,
            depth_intr.cy + self.dv,
            depth_intr.width,
            depth_intr.height,
        )

    def depth_to_colour(
        self, uv_d: np.ndarray, intr: Intrinsics, z: np.ndarray | None = None
    ) -> np.ndarray:
        """(N, 2) depth pixels (and their (N,) depths, metres, where b != 0) -> (N, 2) colour
        pixels (float64)."""
        uv = np.asarray(uv_d, np.float64)
        c = np.array([intr.cx, intr.cy])
        out = self.scale * (uv - c) + c + np.array([self.du, self.dv])
        if self.is_similarity:
            return out
        if z is None:
            raise ValueError("a registration with a baseline needs the depth of each pixel")
        f = self.scale * np.array([intr.fx, intr.fy])
        return out - f * self.colour_centre[:2] / np.asarray(z, np.float64)[:, None]

    def warp_depth(self, depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
        """Resample a (H, W) depth map onto the colour pixel grid. Depth is never interpolated
        across an edge: a similarity is resampled by nearest neighbour; with a baseline the
        map depends on depth, so each reading is splatted to its nearest colour pixel (the
        nearer reading wins) and a gap of the splat with at least 5 of its 3×3 neighbours
        filled takes the farthest of them (a gap beside an edge is background
        that the nearer surface's shift uncovered). Pixels that nothing maps to are 0."""
        if self.is_identity:
            return np.asarray(depth, np.float32)
        if not self.is_similarity:
            return self._splat(np.asarray(depth, np.float32), intr)
        h, w = depth.shape
        uc, vc = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        ud = (uc - intr.cx - self.du) / self.scale + intr.cx
        vd = (vc - intr.cy - self.dv) / self.scale + intr.cy
        return cv2.remap(
            np.asarray(depth, np.float32),
            ud.astype(np.float32),
            vd.astype(np.float32),
            cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )

    def _splat(self, depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
        h, w = depth.shape
        vv, uu = np.nonzero(valid_depth(depth))
        z = depth[vv, uu]
        uv = np.rint(self.depth_to_colour(np.stack([uu, vv], 1), intr, z)).astype(np.int64)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        uv, z = uv[ok], z[ok]
        far_first = np.argsort(-z, kind="stable")
        out = np.zeros((h, w), np.float32)
        out[uv[far_first, 1], uv[far_first, 0]] = z[far_first]  # later (nearer) writes win
        hole = out == 0
        farthest = cv2.dilate(out, np.ones((3, 3), np.uint8))
        filled_nbrs = cv2.blur((~hole).astype(np.float32), (3, 3))
        gap = hole & (filled_nbrs >= 5.0 / 9.0)
        out[gap] = farthest[gap]
        return out


def depth_edges(depth: np.ndarray, rel_jump: float = 0.05) -> np.ndarray:
    """(H, W) bool: occluding-contour pixels, i.e. the nearer pixel of every 4-neighbour pair
    whose (valid) depths differ by more than ``rel_jump`` × the nearer depth. Jumps to missing
    readings are not edges (their location is unreliable)."""
    d = np.asarray(depth, np.float64)
    ok = valid_depth(d)
    e = np.zeros(d.shape, bool)
    for axis in (0, 1):
        a = d[:-1, :] if axis == 0 else d[:, :-1]
        b = d[1:, :] if axis == 0 else d[:, 1:]
        va = ok[:-1, :] if axis == 0 else ok[:, :-1]
        vb = ok[1:, :] if axis == 0 else ok[:, 1:]
        both = va & vb
        near = np.minimum(a, b)
        jump = both & (np.abs(a - b) > rel_jump * near)
        a_near = jump & (a < b)
        b_near = jump & (b <= a)
        if axis == 0:
            e[:-1, :] |= a_near
            e[1:, :] |= b_near
        else:
            e[:, :-1] |= a_near
            e[:, 1:] |= b_near
    return e


def estimate_depth_registration(
    rgbs: list[np.ndarray],
    depths: list[np.ndarray],
    intr: Intrinsics,
    *,
    scale_range: tuple[float, float] = (0.8, 1.2),
    shift_range_px: float = 40.0,
    truncate_px: float = 10.0,
    max_edge_points: int = 20000,
    seed: int = 0,
    min_gain_px: float = 0.5,
    min_gain_rel: float = 0.1,
    baseline: bool = False,
    baseline_range_m: float = 0.06,
) -> tuple[DepthRegistration, dict]:
    """Fit a DepthRegistration by aligning depth edges to colour edges (chamfer matching),
    and keep it only where it clearly beats the identity.

    The occluding contours of the depth map must fall on intensity edges of the colour image
    (Canny); the cost is the mean truncated distance from each mapped depth-edge pixel to the
    nearest colour edge (distance transform), summed over the given frames. Grid search over
    (s, du, dv), coarse (0.02, 4 px) then fine (0.005, 1 px) around the best. No ground truth
    is used: this is self-calibration from the sequence's own frames.

    The gate: the chamfer cost is flat to within a few hundredths of a pixel around the right
    answer on data that is already registered (Canny and the depth contours do not sit on the
    same pixel to better than ~1 px), so the free fit wanders there (a 0.5 % scale, a 3 px
    shift) for no gain. The fitted map is returned only when it lowers the cost below the
    identity's by at least ``min_gain_px`` and by at least ``min_gain_rel`` of the identity's
    cost; otherwise the identity is. Measured on redkitchen (7-Scenes, unregistered Kinect v1)
    windows 300-349, 600-649, 900-949: gains 1.41, 1.48, 2.04 px (21-31 %); the same frames
    after warping their depth by the fitted map (registered data): gains 0.00-0.01 px.

    Args:
        rgbs: list of (H, W, 3) uint8; depths: list of (H, W) metres (same frames).
        intr: intrinsics the depth maps come with (the map is about its principal point).
        scale_range, shift_range_px: search box.
        truncate_px: distances are clipped here, so colour texture absent from depth costs
            no more than a constant.
        max_edge_points: per frame, a seeded random subset of depth-edge pixels.
        min_gain_px, min_gain_rel: the gate (above); 0 and 0 accept any fit.
        baseline: also fit the colour camera's centre b (DepthRegistration): after the
            similarity, b_x over ±``baseline_range_m`` (1 cm steps, with du re-searched, since
            at one depth the two trade) and then b_x, b_y, s, du, dv together around the best
            (0.25 cm, 0.5 cm, 0.0025, 1 px). On the three redkitchen windows: b_x = 3.75 /
            3.5 / 3.5 cm, b_y = −0.5 cm, s = 0.90 on all, the edge cost 5-12 % below the
            similarity's (``scripts/check_depth_baseline.py``).

    Returns:
        (registration, info) with info = {"cost": cost of the returned map (px),
        "cost_identity": cost at the identity (px), "num_edge_points": ..., "accepted":
        whether the fitted map beat the gate, "fitted": {"scale", "du", "dv", "cost"} of the
        fit, accepted or not, with "bx", "by" where ``baseline``}.
    """
    if not (min_gain_px >= 0 and min_gain_rel >= 0):
        raise ValueError(
            f"min_gain_px and min_gain_rel must be >= 0, got {min_gain_px}, {min_gain_rel}"
        )
    if len(rgbs) != len(depths) or not rgbs:
        raise ValueError("need the same positive number of colour and depth images")
    rng = np.random.default_rng(seed)
    data = []
    for rgb, depth in zip(rgbs, depths):
        gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
        gray = cv2.GaussianBlur(gray, (5, 5), 1.0)
        med = float(np.median(gray))
        edges = cv2.Canny(gray, 0.66 * med, 1.33 * med) > 0
        dt = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 5)
        dt = np.minimum(dt, truncate_px).astype(np.float32)
        vv, uu = np.nonzero(depth_edges(depth))
        if len(uu) > max_edge_points:
            pick = rng.choice(len(uu), max_edge_points, replace=False)
            uu, vv = uu[pick], vv[pick]
        inv_z = 1.0 / np.asarray(depth, np.float64)[vv, uu]
        data.append((dt, uu.astype(np.float64) - intr.cx, vv.astype(np.float64) - intr.cy, inv_z))
    n_pts = int(sum(len(d[1]) for d in data))
    if n_pts < 100:
        raise ValueError(f"too few depth edges ({n_pts}) to estimate a registration")
    h, w = data[0][0].shape

    def cost(s: float, du: float, dv: float, bx: float = 0.0, by: float = 0.0) -> float:
        tot, cnt = 0.0, 0
        for dt, x, y, inv_z in data:
            u = np.rint(s * (x - intr.fx * bx * inv_z) + intr.cx + du).astype(np.int64)
            v = np.rint(s * (y - intr.fy * by * inv_z) + intr.cy + dv).astype(np.int64)
            ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            # Points that leave the image cost the truncation (no free lunch for shrinking).
            tot += float(dt[v[ok], u[ok]].sum()) + truncate_px * float((~ok).sum())
            cnt += len(u)
        return tot / max(cnt, 1)

    def search(ss, dus, dvs):
        best = (np.inf, 1.0, 0.0, 0.0)
        for s in ss:
            for du in dus:
                for dv in dvs:
                    c = cost(s, du, dv)
                    if c < best[0]:
                        best = (c, float(s), float(du), float(dv))
        return best

    lo, hi = scale_range
    r = shift_range_px
    c0, s0, du0, dv0 = search(
        np.arange(lo, hi + 1e-9, 0.02), np.arange(-r, r + 1e-9, 4.0), np.arange(-r, r + 1e-9, 4.0)
    )
    c1, s1, du1, dv1 = search(
        np.arange(s0 - 0.02, s0 + 0.02 + 1e-9, 0.005),
        np.arange(du0 - 4, du0 + 4 + 1e-9, 1.0),
        np.arange(dv0 - 4, dv0 + 4 + 1e-9, 1.0),
    )
    fitted = {"scale": round(s1, 4), "du": du1, "dv": dv1, "cost": c1}
    if baseline:
        c1, s1, du1, dv1, bx1, by1 = _fit_baseline(cost, s1, du1, dv1, baseline_range_m)
        fitted = {"scale": round(s1, 4), "du": du1, "dv": dv1, "bx": bx1, "by": by1, "cost": c1}
    c_id = cost(1.0, 0.0, 0.0)
    gain = c_id - c1
    accepted = bool(gain >= min_gain_px and gain >= min_gain_rel * c_id)
    info = {
        "cost": c1 if accepted else c_id,
        "cost_identity": c_id,
        "num_edge_points": n_pts,
        "accepted": accepted,
        "fitted": fitted,
    }
    if not accepted:
        return DepthRegistration(), info
    return DepthRegistration(
        fitted["scale"], fitted["du"], fitted["dv"], fitted.get("bx", 0.0), fitted.get("by", 0.0)
    ), info


def _fit_baseline(cost, s0: float, du0: float, dv0: float, range_m: float) -> tuple:
    """Grid search of (s, du, dv, b_x, b_y) from a fitted similarity (s0, du0, dv0): b_x in
    1 cm steps with du over ±20 px, then all five around the best -> (cost, s, du, dv, bx, by)."""

    def grid(centre, half, step):
        return centre + np.arange(-half, half + 1e-9, step)

    best = (np.inf, s0, du0, dv0, 0.0, 0.0)
    for bx in grid(0.0, range_m, 0.01):
        for s in grid(s0, 0.01, 0.01):
            for du in grid(du0, 20.0, 2.0):
                for dv in grid(dv0, 4.0, 2.0):
                    c = cost(s, du, dv, bx)
                    if c < best[0]:
                        best = (c, s, du, dv, bx, 0.0)
    _, s1, du1, dv1, bx1, _ = best
    for bx in grid(bx1, 0.01, 0.0025):
        for by in grid(0.0, 0.01, 0.005):
            for s in grid(s1, 0.005, 0.0025):
                for du in grid(du1, 2.0, 1.0):
                    for dv in grid(dv1, 2.0, 1.0):
                        c = cost(s, du, dv, bx, by)
                        if c < best[0]:
                            best = (c, s, du, dv, bx, by)
    c, s, du, dv, bx, by = best
    return c, float(s), float(du), float(dv), round(float(bx), 5), round(float(by), 5)
