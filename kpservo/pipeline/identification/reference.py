"""The reference frame I_0: captured (the excitation's recorder, still frames averaged) and
its 3-D points re-measured through the sequence's poses."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from kpservo.geometry.reprojection import ray_depth_samples
from kpservo.pipeline.protocols import Actuator, RGBDSource
from kpservo.rgbd import RGBDFrame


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
