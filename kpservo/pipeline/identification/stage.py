"""The identification stage itself (paper Section II-A): track, pose, configuration space, M.

``identify_from_frames`` works on recorded frames (no hardware); ``run_identification`` records
them first (``reference.record_excitation``) on any ``RGBDSource`` + ``Actuator`` pair.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import jax.numpy as jnp
import numpy as np

from kpservo.identify import discover_config_space, fit_input_map_report
from kpservo.pipeline.estimate import PoseEstimator
from kpservo.pipeline.identification.config import IdentificationConfig
from kpservo.pipeline.identification.masks import grid_seeds, hull_body_mask, silhouette_interior
from kpservo.pipeline.identification.reference import record_excitation, refine_reference_points
from kpservo.pipeline.identification.store import Identification
from kpservo.pipeline.protocols import Actuator, RGBDSource
from kpservo.rgbd import RGBDFrame
from kpservo.vision.camera import frame_points
from kpservo.vision.matchers.protocol import mask_keep
from kpservo.vision.motion import discover_moving_keypoints, motion_union
from kpservo.vision.trackers import make_tracker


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
    body0 = interior if use_interior else hull_body_mask(images[0], moving.uv0)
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
