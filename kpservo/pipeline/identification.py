"""Identification stage (paper Section II-A): excite, record, track, pose, configuration space, M.

Runs on any ``RGBDSource`` + ``Actuator`` pair (the simulated T-shape, the RVR+ twin, a replayed
recording, the real robot): the method never learns where its correspondences come from.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from kpservo.geometry.reprojection import ray_depth_samples
from kpservo.identify import ConfigSpace, discover_config_space, fit_input_map_report
from kpservo.identify.configspace import (
    DEFAULT_MIN_EXPLAINED,
    DEFAULT_NOISE_FLOOR_T_M,
    TRACKED_NOISE_FLOOR_R_RAD,
)
from kpservo.pipeline.estimate import PoseEstimator, PoseEstimatorConfig
from kpservo.pipeline.protocols import Actuator, RGBDSource
from kpservo.rgbd import Intrinsics, RGBDFrame
from kpservo.vision.camera import DEPTH_METHODS, frame_points
from kpservo.vision.matchers.protocol import mask_keep
from kpservo.vision.motion import (
    background_median,
    discover_moving_keypoints,
    motion_masks,
    motion_union,
)
from kpservo.vision.trackers import make_tracker

FORMAT = "kpservo.identification"
VERSION = 1


@dataclasses.dataclass(frozen=True)
class DepthSamplingConfig:
    """How depth is read at a keypoint (see kpservo.vision.camera.sample_depth).

    Attributes:
        method: "nearest", "bilinear" or "median".
        window: median window, pixels (odd). A 5×5 median cuts i.i.d. depth noise ~4×.
        edge_threshold: reject samples whose window spans more than this fraction of z.
    """

    method: str = "median"
    window: int = 5
    edge_threshold: float | None = None

    def __post_init__(self) -> None:
        # sample_depth checks the same, but only once frames are in: refuse at start-up.
        if self.method not in DEPTH_METHODS:
            raise ValueError(f"depth method must be one of {DEPTH_METHODS}, got {self.method!r}")
        if self.method == "median" and (self.window < 1 or self.window % 2 == 0):
            raise ValueError(f"depth window must be a positive odd number, got {self.window}")
        if self.edge_threshold is not None and not self.edge_threshold > 0:
            raise ValueError(f"edge_threshold must be positive or None, got {self.edge_threshold}")

    def kwargs(self) -> dict:
        return {"method": self.method, "window": self.window, "edge_threshold": self.edge_threshold}


@dataclasses.dataclass(frozen=True)
class IdentificationConfig:
    """Settings of the identification stage (plain values; every field documented).

    Attributes:
        tracker: temporal tracker name ("lk", "cotracker3").
        max_seeds: keypoints seeded over the whole first image.
        body_seed_spacing_px: after the moving region is found, a grid of seeds with this
            spacing is laid inside the body's silhouette in I_0 (far denser than corner
            detection gives: the anchored LK tracks any textured patch); they must pass the same
            displacement test. 0 disables the second pass.
        min_visible_fraction: keep keypoints tracked in at least this fraction of the frames.
        min_displacement_px: a seed is on the body if it moves at least this far (paper: 10 px).
        edge_margin_px: drop keypoints closer than this to the body's silhouette in I_0. Corners
            on the outline are not body-fixed (their LK windows straddle the background and
            slide along the edge) and their depth mixes body and background.
        depth: depth sampling at keypoints.
        estimator: RANSAC-KU settings.
        ratio_threshold: σ_d/σ_{d+1} rank threshold (paper: 10).
        noise_floor_t_m, noise_floor_r_rad: RMS amplitude below which a principal direction
            counts as noise (see discover_config_space); the defaults and their reasons are
            ``identify.configspace`` (``TRACKED_NOISE_FLOOR_R_RAD``: the batch engine's too).
        translation_origin: "pivot" (pivot-compensated translations) or "raw" (paper's KU t).
        min_explained: with the pivot, a principal direction counts as motion only if the
            excitation commands explain this share (R²) of its per-step increments (see
            discover_config_space, ``DEFAULT_MIN_EXPLAINED``); 0 = the paper's rule alone.
        robust_fit: fit M with a Huber loss (IRLS) instead of plain least squares.
        still_frames: K, frames of the still body recorded before the excitation; I_0's depth
            is their per-pixel mean (``average_still_frames``), the reference 3D points of every
            pose. A stereo camera's per-frame depth jitter averages out over them (its static
            error does not); 30 is about 3 s at 10 Hz. 1 = a single frame.
        reference_passes: times the reference points' depth is re-measured through the
            sequence's poses (``refine_reference_points``: the static error, fixed in image
            coordinates, averages out as the body moves) and the poses estimated again. 0 = off.
        seed: base of the RANSAC keys.
    """

    tracker: str = "lk_anchored"
    max_seeds: int = 1000
    body_seed_spacing_px: int = 3
    min_visible_fraction: float = 0.5
    min_displacement_px: float = 10.0
    edge_margin_px: int = 6
    depth: DepthSamplingConfig = dataclasses.field(default_factory=DepthSamplingConfig)
    estimator: PoseEstimatorConfig = dataclasses.field(default_factory=PoseEstimatorConfig)
    ratio_threshold: float = 10.0
    noise_floor_t_m: float = DEFAULT_NOISE_FLOOR_T_M
    noise_floor_r_rad: float = TRACKED_NOISE_FLOOR_R_RAD
    translation_origin: str = "pivot"
    min_explained: float = DEFAULT_MIN_EXPLAINED
    robust_fit: bool = False
    still_frames: int = 30
    reference_passes: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        if self.still_frames < 1:
            raise ValueError(f"still_frames must be >= 1, got {self.still_frames}")
        if not 0.0 <= self.min_explained < 1.0:
            raise ValueError(f"min_explained must lie in [0, 1), got {self.min_explained}")
        if self.reference_passes < 0:
            raise ValueError(f"reference_passes must be >= 0, got {self.reference_passes}")
        if self.max_seeds < 3:
            raise ValueError(
                f"max_seeds must be >= 3 (a pose needs 3 keypoints), got {self.max_seeds}"
            )
        if not self.min_displacement_px > 0:
            raise ValueError(
                f"min_displacement_px must be positive, got {self.min_displacement_px}"
            )
        if not 0.0 <= self.min_visible_fraction <= 1.0:
            raise ValueError(
                f"min_visible_fraction must lie in [0, 1], got {self.min_visible_fraction}"
            )
        if self.edge_margin_px < 0 or self.body_seed_spacing_px < 0:
            raise ValueError("edge_margin_px and body_seed_spacing_px must be >= 0")
        if not self.ratio_threshold >= 1.0:
            raise ValueError(f"ratio_threshold must be >= 1, got {self.ratio_threshold}")
        if self.translation_origin not in ("pivot", "raw"):
            raise ValueError(
                f"translation_origin must be 'pivot' or 'raw', got {self.translation_origin!r}"
            )


@dataclasses.dataclass
class Identification:
    """What the identification stage learned, and what the servo stage needs of it.

    Attributes:
        space: ConfigSpace (fixed-shape; ``space.d_t``, ``space.d_r`` for people).
        M: (d, m) input map q̇ = M u over the active configuration entries.
        fit: diagnostics of the M fit (cond, residual_rms, rank, ok as Python values).
        dt: control interval, seconds.
        reference: I_0 (rgb, depth, intrinsics) the poses are relative to.
        body_mask: (H, W) bool, the body's interior in I_0: its silhouette eroded by
            ``edge_margin_px`` (re-identification detects I_0 features only there, so that no
            matched keypoint sits on the outline, where depth mixes body and background).
        motion_mask: (H, W) bool, everywhere the body went during the excitation.
        uv0: (N, 2) the moving keypoints in I_0. P0: (N, 3) their 3-D positions, valid0 (N,).
        commands: (T, m) the excitation. rotations (T+1, 3, 3), translations (T+1, 3),
            pose_ok (T+1,), num_inliers (T+1,), q (T+1, 6): per-frame estimates.
        timings: seconds per sub-stage.
    """

    space: ConfigSpace
    M: np.ndarray
    fit: dict
    dt: float
    reference: RGBDFrame
    body_mask: np.ndarray
    motion_mask: np.ndarray
    uv0: np.ndarray
    P0: np.ndarray
    valid0: np.ndarray
    commands: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    pose_ok: np.ndarray
    num_inliers: np.ndarray
    q: np.ndarray
    timings: dict = dataclasses.field(default_factory=dict)

    @property
    def dims(self) -> tuple[int, int]:
        return self.space.d_t, self.space.d_r

    # ---- persistence --------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write one versioned ``.npz`` (arrays + a JSON header with a content checksum)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        arrays = _to_arrays(self)
        header = {
            "format": FORMAT,
            "version": VERSION,
            "fit": self.fit,
            "dt": self.dt,
            "timings": self.timings,
            "translation_origin": self.space.translation_origin,
            "intrinsics": dataclasses.asdict(self.reference.intrinsics),
            "reference_timestamp": self.reference.timestamp,
            "checksum": _checksum(arrays),
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, __header__=np.array(json.dumps(header)), **arrays)
        tmp.replace(path)
        return path

    @staticmethod
    def load(path: str | Path) -> Identification:
        """Read a file written by ``save``; a wrong, truncated or corrupt file is a clear error."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"identification file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as exc:  # zipfile.BadZipFile, EOFError, ValueError, OSError
            raise ValueError(f"{path}: not a readable identification file ({exc})") from exc
        if "__header__" not in data:
            raise ValueError(f"{path}: no kpservo header (not an identification file)")
        try:
            header = json.loads(str(data.pop("__header__")))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: corrupt header ({exc})") from exc
        if header.get("format") != FORMAT:
            raise ValueError(f"{path}: format {header.get('format')!r}, expected {FORMAT!r}")
        if header.get("version") != VERSION:
            raise ValueError(
                f"{path}: version {header.get('version')} not supported "
                f"(this build reads {VERSION})"
            )
        if header.get("checksum") != _checksum(data):
            raise ValueError(f"{path}: checksum mismatch (file corrupt or edited)")
        return _from_arrays(data, header)


_SPACE_FIELDS = [f.name for f in dataclasses.fields(ConfigSpace) if f.name != "translation_origin"]
_ARRAY_FIELDS = (
    "M", "body_mask", "motion_mask", "uv0", "P0", "valid0", "commands", "rotations",
    "translations", "pose_ok", "num_inliers", "q",
)  # fmt: skip


def _to_arrays(ident: Identification) -> dict[str, np.ndarray]:
    out = {f"space.{k}": np.asarray(getattr(ident.space, k)) for k in _SPACE_FIELDS}
    out.update({k: np.asarray(getattr(ident, k)) for k in _ARRAY_FIELDS})
    out["reference.rgb"] = ident.reference.rgb
    out["reference.depth"] = ident.reference.depth
    return out


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _from_arrays(data: dict[str, np.ndarray], header: dict) -> Identification:
    missing = [f"space.{k}" for k in _SPACE_FIELDS if f"space.{k}" not in data]
    missing += [k for k in _ARRAY_FIELDS + ("reference.rgb", "reference.depth") if k not in data]
    if missing:
        raise ValueError(f"identification file lacks {missing}")
    space = ConfigSpace(
        **{k: jnp.asarray(data[f"space.{k}"]) for k in _SPACE_FIELDS},
        translation_origin=header["translation_origin"],
    )
    intr = Intrinsics(**header["intrinsics"])
    ref = RGBDFrame(
        data["reference.rgb"], data["reference.depth"], intr, header["reference_timestamp"], 0
    )
    kw = {k: data[k] for k in _ARRAY_FIELDS}
    return Identification(
        space=space,
        fit=header["fit"],
        dt=header["dt"],
        reference=ref,
        timings=header["timings"],
        **kw,
    )


# ---- the stage ------------------------------------------------------------------------


def refine_reference_points(
    P0: np.ndarray,
    valid0: np.ndarray,
    P: np.ndarray,
    valid: np.ndarray,
    estimates: Sequence,
    min_samples: int = 5,
) -> np.ndarray:
    """Re-measure the reference points' depth through the sequence's poses.

    A stereo camera's depth error is largely fixed in image coordinates, so I_0's depth keeps
    it however many still frames are averaged; but as the body moves, each of its points is
    seen through other pixels. Point i of frame k, mapped back by that frame's pose
    (X = Rₖᵀ (Pₖᵢ − tₖ)), is one more reading of the same body point; its depth along the
    reference ray (the ray's parameter s with X ≈ s r, r = K⁻¹[u, v, 1], so s is a z-depth) is
    one sample. The new depth is the median of those samples and I_0's own (needs
    ``min_samples``); the point stays on its ray, as the pixel is the precise part.

    P0: (N, 3) reference points; valid0: (N,); P: (T+1, N, 3) per-frame points; valid:
    (T+1, N); estimates: T+1 PoseEstimates (frame 0 included; frames not ok are skipped).
    -> (N, 3) float32 refined reference points (rows that are not valid0 unchanged).
    """
    P0 = np.asarray(P0, np.float64)
    r = P0 / np.where(P0[:, 2:3] > 0, P0[:, 2:3], 1.0)  # rays with unit z
    samples = [np.where(valid0, P0[:, 2], np.nan)]
    for k, e in enumerate(estimates):
        if k == 0 or not e.ok:
            continue
        s = ray_depth_samples(np.asarray(P[k], np.float64), e.R, e.t, r)
        samples.append(np.where(valid[k] & valid0 & (s > 0), s, np.nan))
    S = np.stack(samples)
    count = np.sum(np.isfinite(S), axis=0)
    z = np.nanmedian(np.where(count[None] >= min_samples, S, 0.0), axis=0)
    use = valid0 & (count >= min_samples) & np.isfinite(z)
    out = np.where(use[:, None], r * z[:, None], P0)
    return out.astype(np.float32)


def average_still_frames(frames: Sequence[RGBDFrame], min_fraction: float = 0.5) -> RGBDFrame:
    """K frames of a still scene -> one frame: the first's colour, the per-pixel mean depth.

    A pixel keeps a reading where at least ``min_fraction`` of the frames have one (holes that
    come and go are filled, a persistent hole stays 0). The frames must share size and camera.
    """
    if len(frames) == 0:
        raise ValueError("average_still_frames needs at least one frame")
    first = frames[0]
    if len(frames) == 1:
        return first
    for f in frames[1:]:
        if f.depth.shape != first.depth.shape or f.intrinsics != first.intrinsics:
            raise ValueError("still frames differ in size or intrinsics")
    D = np.stack([np.asarray(f.depth, np.float32) for f in frames])
    has = np.isfinite(D) & (D > 0)
    count = has.sum(0)
    mean = np.where(has, D, 0.0).sum(0, dtype=np.float64) / np.maximum(count, 1)
    depth = np.where(count >= max(1.0, min_fraction * len(frames)), mean, 0.0)
    return dataclasses.replace(first, depth=depth.astype(np.float32))


def record_excitation(
    source: RGBDSource,
    actuator: Actuator,
    commands: np.ndarray,
    dt: float,
    *,
    still_frames: int = 1,
    progress: Callable[[int, int], None] | None = None,
    on_frame: Callable[[RGBDFrame, np.ndarray | None], None] | None = None,
) -> list[RGBDFrame]:
    """Capture I_0, then apply each command for dt and capture: T+1 frames for T commands.

    With ``still_frames`` K > 1, I_0 is ``average_still_frames`` of K captures of the still
    body (the first one's colour and timestamp). The actuator is stopped at the end and on any
    error.
    """
    commands = np.asarray(commands, np.float64)
    if commands.ndim != 2 or commands.shape[1] != actuator.num_inputs:
        raise ValueError(f"commands must be (T, {actuator.num_inputs}), got {commands.shape}")
    if still_frames < 1:
        raise ValueError(f"still_frames must be >= 1, got {still_frames}")
    frames = [average_still_frames([source.capture() for _ in range(int(still_frames))])]
    if on_frame:
        on_frame(frames[0], None)
    try:
        for k, u in enumerate(commands):
            actuator.apply(u, dt)
            frames.append(source.capture())
            if on_frame:
                on_frame(frames[-1], u)
            if progress:
                progress(k + 1, len(commands))
    finally:
        actuator.stop()
    return frames


def identify_from_frames(
    frames: Sequence[RGBDFrame],
    commands: np.ndarray,
    dt: float,
    cfg: IdentificationConfig | None = None,
) -> Identification:
    """Frames I_0..I_T and commands u_0..u_{T−1} -> Identification (no hardware involved)."""
    cfg = cfg or IdentificationConfig()
    commands = np.asarray(commands, np.float64)
    T = len(frames) - 1
    if commands.shape[0] != T:
        raise ValueError(
            f"{len(frames)} frames need {len(frames) - 1} commands, got {commands.shape[0]}"
        )
    if T < 3:
        raise ValueError(f"identification needs at least 3 commands, got {T}")
    timings = {}
    images = [f.rgb for f in frames]

    t0 = time.perf_counter()
    tracker = make_tracker(cfg.tracker)
    moving = discover_moving_keypoints(
        images,
        tracker=tracker,
        max_seeds=cfg.max_seeds,
        min_displacement_px=cfg.min_displacement_px,
        min_visible_fraction=cfg.min_visible_fraction,
    )
    # The body's silhouette in I_0, eroded: seeds the second pass, filters the keypoints and
    # becomes the body mask (one temporal median over the sequence, computed once).
    interior = silhouette_interior(images, cfg.edge_margin_px)
    if cfg.body_seed_spacing_px > 0 and moving.uv0.shape[0] >= 3:
        # Second pass: dense seeds inside the silhouette of the region that moved.
        seeds = grid_seeds(images[0], interior, cfg.body_seed_spacing_px)
        if seeds.shape[0] >= 3:
            tr = make_tracker(cfg.tracker).track(images, seeds)
            disp = np.where(tr.visible, np.linalg.norm(tr.uv - tr.uv[:1], axis=2), 0.0).max(0)
            keep = (disp >= cfg.min_displacement_px) & (
                tr.visible.mean(0) >= cfg.min_visible_fraction
            )
            if keep.sum() > moving.uv0.shape[0]:
                moving = dataclasses.replace(
                    moving, uv0=seeds[keep], tracks=tr.uv[:, keep], visible=tr.visible[:, keep],
                    displacement_px=disp[keep].astype(np.float32),
                )  # fmt: skip
    timings["track_s"] = time.perf_counter() - t0
    if cfg.edge_margin_px > 0 and moving.uv0.shape[0]:
        keep = mask_keep(moving.uv0, interior)
        moving = dataclasses.replace(
            moving, uv0=moving.uv0[keep], tracks=moving.tracks[:, keep],
            visible=moving.visible[:, keep], displacement_px=moving.displacement_px[keep],
        )  # fmt: skip
    n = moving.uv0.shape[0]
    if n < 3:
        raise ValueError(
            f"only {n} moving keypoints found (need ≥ 3): is the body textured and did it move "
            f"≥ {cfg.min_displacement_px} px?"
        )

    t0 = time.perf_counter()
    P = np.zeros((T + 1, n, 3), np.float32)
    valid = np.zeros((T + 1, n), bool)
    for k, f in enumerate(frames):
        P[k], valid[k] = frame_points(f, moving.tracks[k], **cfg.depth.kwargs())
    valid &= moving.visible
    est = PoseEstimator(cfg.estimator, frames[0].intrinsics, seed=cfg.seed)
    seen = moving.visible & valid[0][None]
    ests = est.batch(P[0], P, valid & valid[0][None], uv=moving.tracks, seen=seen)
    for _ in range(cfg.reference_passes):
        # the reference depth, re-measured through every frame's pose (module docstring)
        P[0] = refine_reference_points(P[0], valid[0], P, valid & valid[0][None], ests)
        ests = est.batch(P[0], P, valid & valid[0][None], uv=moving.tracks, seen=seen)
    timings["pose_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    R = np.stack([e.R for e in ests]).astype(np.float32)
    t = np.stack([e.t for e in ests]).astype(np.float32)
    ok = np.array([e.ok for e in ests])
    if ok.sum() < max(3, T // 2):
        raise ValueError(
            f"pose estimation failed in {int((~ok).sum())} of {T + 1} frames: too few keypoints "
            "tracked with valid depth"
        )
    centroid = P[0][valid[0]].mean(axis=0)
    space = discover_config_space(
        jnp.asarray(R),
        jnp.asarray(t),
        ratio_threshold=cfg.ratio_threshold,
        noise_floor_t=cfg.noise_floor_t_m,
        noise_floor_r=cfg.noise_floor_r_rad,
        translation_origin=cfg.translation_origin,
        ref_centroid=jnp.asarray(centroid),
        valid=jnp.asarray(ok),
        # the commands let the pivot estimate project the inputs out (exact without noise)
        inputs=jnp.asarray(commands, jnp.float32) if cfg.translation_origin == "pivot" else None,
        min_explained=cfg.min_explained,
    )
    q = np.asarray(space.to_configs(jnp.asarray(R), jnp.asarray(t)))
    qd = np.asarray(space.trim(jnp.asarray(q)))
    step_ok = ok[:-1] & ok[1:]
    fit = fit_input_map_report(
        jnp.asarray(qd), jnp.asarray(commands, jnp.float32), dt, valid=jnp.asarray(step_ok),
        robust=cfg.robust_fit,
    )  # fmt: skip
    timings["identify_s"] = time.perf_counter() - t0
    fit_info = {
        "cond": float(fit.cond),
        "residual_rms": float(fit.residual_rms),
        "rank": int(fit.rank),
        "ok": bool(fit.ok),
        "num_samples": int(fit.num_samples),
    }
    union = motion_union(images)
    use_interior = cfg.edge_margin_px > 0 and mask_keep(moving.uv0, interior).mean() >= 0.5
    # the hull when the silhouette misses most of the body's keypoints (colours like the floor)
    body0 = interior if use_interior else _body_mask(images[0], moving.uv0)
    return Identification(
        space=space,
        M=np.asarray(fit.M, np.float64),
        fit=fit_info,
        dt=float(dt),
        reference=frames[0],
        body_mask=body0,
        motion_mask=union | body0,
        uv0=moving.uv0,
        P0=P[0],
        valid0=valid[0],
        commands=commands,
        rotations=R,
        translations=t,
        pose_ok=ok,
        num_inliers=np.array([e.num_inliers for e in ests]),
        q=q,
        timings=timings,
    )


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


def _body_mask(image: np.ndarray, uv: np.ndarray, dilate_px: int = 12) -> np.ndarray:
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


def run_identification(
    source: RGBDSource,
    actuator: Actuator,
    commands: np.ndarray,
    dt: float,
    cfg: IdentificationConfig | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
    on_frame: Callable[[RGBDFrame, np.ndarray | None], None] | None = None,
) -> tuple[Identification, list[RGBDFrame]]:
    """Excite and record (``record_excitation``), then ``identify_from_frames``."""
    t0 = time.perf_counter()
    cfg = cfg or IdentificationConfig()
    frames = record_excitation(
        source, actuator, commands, dt, still_frames=cfg.still_frames, progress=progress,
        on_frame=on_frame,
    )  # fmt: skip
    record_s = time.perf_counter() - t0
    ident = identify_from_frames(frames, commands, dt, cfg)
    ident.timings["record_s"] = record_s
    return ident, frames
