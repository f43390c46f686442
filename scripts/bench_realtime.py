"""Per-step compute of the RVR+ real-time loop: LK on ~300 keypoints + pose estimator + control.

    python scripts/bench_realtime.py [--keypoints 300] [--frames 40] [--repeats 5]
                                     [--out results/bench_realtime.json]

Frames: 640×400 RGB-D of the MuJoCo twin turning in place (rendered once, before timing: the
rendering is the camera's job, not the loop's). The reference 3-D points are
what the pipeline's are: I_0's depth averaged over the identification's still frames
(``IdentificationConfig.still_frames`` captures of the body at rest, ``average_still_frames``).
A single noisy frame instead tilts the reprojection fit, which takes the reference as exact:
1.41° against KU's 0.91° here, where with the averaged reference the fit is the better one.

One step is what AxisServo does per frame after acquisition: track the keypoints into the new
frame (anchored pyramidal LK + forward–backward, ``TrackingConfig(tracker="lk_anchored")``; the
servo's default ``lk`` adds a per-point affine refinement: ``--tracker lk``), sample depth
(5×5 median) and back-project, the pose estimator against the reference points (the
pipeline's: RANSAC-KU, then the reprojection fit started from the KU and the last pose), map
the pose to the configuration (``config_of``: the jitted ``to_config``), one PD step
(``_ScalarPD``: the jitted ``pd_step``).

Rows (same frames, same keypoints, measured in this run):
  jax          the loop as shipped: the JAX PoseEstimator with the real-time settings
               (``REALTIME_ESTIMATOR``, TrackingConfig's default; --hypotheses,
               --refine-iterations override them)
  jax_default  the same with the estimator's defaults (``PoseEstimatorConfig()``): the
               accuracy the real-time settings must keep
  numpy        baseline: the same step with a vectorised NumPy RANSAC-Kabsch (256 hypotheses)
  cv2_affine   baseline: the same step with cv2.estimateAffine3D (RANSAC; affine, not rigid)
Each row: warm-up pass, then the median (and p90) over repeats × frames of the step time; the
ratio is baseline / jax. The breakdown times the jax row's parts in one more pass. The load
average is printed before and after (another process on these 2 cores shows in every figure).
Runs unchanged on a CUDA GPU if JAX sees one (LK stays on the CPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]

import cv2  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from kpservo.identify import discover_config_space  # noqa: E402
from kpservo.pipeline.estimate import (  # noqa: E402
    REALTIME_ESTIMATOR,
    PoseEstimator,
    PoseEstimatorConfig,
)
from kpservo.pipeline.identification import (  # noqa: E402
    IdentificationConfig,
    average_still_frames,
    grid_seeds,
)
from kpservo.pipeline.rvr.axis import AxisServoConfig, _ScalarPD, config_of  # noqa: E402
from kpservo.sim.rvr import RVRTwin, RVRTwinConfig  # noqa: E402
from kpservo.vision.camera import frame_points  # noqa: E402
from kpservo.vision.trackers import make_tracker  # noqa: E402


def render(n_frames: int, seed: int, still_frames: int):
    """Twin turning in place at ~0.9 rad/s: frames, true relative poses, body mask of frame 0,
    and I_0 (frame 0's colour, the mean depth of ``still_frames`` captures of the body at
    rest, as the identification records it)."""
    with RVRTwin(RVRTwinConfig(seed=seed)) as twin:
        twin.reset(pose_2d=np.array([0.03, -0.02, 0.3]))
        T0 = twin.body_pose_cam()
        still = [twin.capture() for _ in range(still_frames)]
        frames, rel = [still[0]], [twin.relative_pose(T0, T0)]
        uv, _ = twin.project_points(twin.top_plate_corners())
        for _ in range(n_frames - 1):
            twin.apply(np.array([0.0, 0.9]), 0.1)
            frames.append(twin.capture())
            rel.append(twin.relative_pose(twin.body_pose_cam(), T0))
    mask = np.zeros(frames[0].depth.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(uv).astype(np.int32), 1)
    mask = cv2.erode(mask, np.ones((9, 9), np.uint8)).astype(bool)
    return frames, rel, mask, average_still_frames(still)


def numpy_ransac_kabsch(rng, P, Q, valid, num_hypotheses=256, threshold=0.02):
    """Vectorised NumPy RANSAC-Kabsch (the baseline): 3-point samples, batched SVD Kabsch,
    inlier count, refit on the best set. P, Q: (N, 3) -> (R, t, inliers)."""
    idx = np.flatnonzero(valid)
    P, Q = P[idx].astype(np.float64), Q[idx].astype(np.float64)
    s = np.stack([rng.choice(len(idx), 3, replace=False) for _ in range(num_hypotheses)])
    A, B = P[s], Q[s]  # (H, 3, 3)
    ca, cb = A.mean(1, keepdims=True), B.mean(1, keepdims=True)
    H = np.einsum("hni,hnj->hij", A - ca, B - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("hji,hkj->hik", Vt, U)))
    D = np.zeros_like(H)
    D[:, 0, 0], D[:, 1, 1], D[:, 2, 2] = 1, 1, d
    R = np.einsum("hji,hjk,hlk->hil", Vt, D, U)  # V D Uᵀ
    t = cb[:, 0] - np.einsum("hij,hj->hi", R, ca[:, 0])
    r = np.linalg.norm(np.einsum("hij,nj->hni", R, P) + t[:, None] - Q[None], axis=2)
    best = int(np.argmax((r < threshold).sum(1)))
    inl = r[best] < threshold
    a, b = P[inl], Q[inl]
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    dd = np.sign(np.linalg.det(Vt.T @ U.T))
    Rb = Vt.T @ np.diag([1, 1, dd]) @ U.T
    out = np.zeros(len(valid), bool)
    out[idx[inl]] = True
    return Rb, cb - Rb @ ca, out


def cv2_affine(P, Q, valid, threshold=0.02):
    idx = np.flatnonzero(valid)
    _, A, inl = cv2.estimateAffine3D(P[idx].astype(np.float64), Q[idx].astype(np.float64),
                                     ransacThreshold=threshold, confidence=0.99)  # fmt: skip
    A = np.eye(3, 4) if A is None else A
    U, _, Vt = np.linalg.svd(A[:, :3])  # nearest rotation, for the configuration map
    out = np.zeros(len(valid), bool)
    if inl is not None:
        out[idx[inl.ravel().astype(bool)]] = True
    return U @ Vt, A[:, 3], out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keypoints", type=int, default=300)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--hypotheses", type=int, default=REALTIME_ESTIMATOR.num_hypotheses,
                    help="RANSAC hypotheses per frame")  # fmt: skip
    ap.add_argument("--refine", default=PoseEstimatorConfig.refine,
                    help="reprojection (default) | ray | none")  # fmt: skip
    ap.add_argument("--refine-iterations", type=int, default=REALTIME_ESTIMATOR.refine_iterations,
                    help="Gauss–Newton / Levenberg–Marquardt steps")  # fmt: skip
    ap.add_argument("--tracker", default="lk_anchored", help="lk_anchored (default) | lk")
    ap.add_argument(
        "--no-lk-refine",
        action="store_true",
        help="lk: skip the template alignment to the seed frame (drifts; faster)",
    )
    ap.add_argument("--predict-points", type=int, default=None,
                    help="lk_anchored: frame-to-frame pass on this many points")  # fmt: skip
    ap.add_argument("--still-frames", type=int, default=IdentificationConfig.still_frames,
                    help="captures averaged into I_0's depth (the reference points)")  # fmt: skip
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "results" / "bench_realtime.json")
    args = ap.parse_args()

    load_before = os.getloadavg()
    print(f"load average before: {load_before[0]:.2f} {load_before[1]:.2f} {load_before[2]:.2f}")
    tkw = {"refine": False} if args.tracker == "lk" and args.no_lk_refine else {}
    if args.predict_points is not None:
        tkw["predict_points"] = args.predict_points
    frames, rel, mask, I0 = render(args.frames, args.seed, args.still_frames)
    intr = frames[0].intrinsics
    # Trackable grid points on the top plate (as the identification seeds the body), thinned
    # evenly to the requested count.
    uv0 = grid_seeds(frames[0].rgb, mask, 3)
    uv0 = uv0[np.linspace(0, len(uv0) - 1, min(args.keypoints, len(uv0))).astype(int)]
    P0, v0 = frame_points(I0, uv0, method="median", window=5)
    uv0, P0 = uv0[v0], P0[v0]
    n_kp = len(uv0)
    R_true = np.stack([np.asarray(p.R) for p in rel]).astype(np.float32)
    t_true = np.stack([np.asarray(p.t) for p in rel]).astype(np.float32)
    space = discover_config_space(jnp.asarray(R_true), jnp.asarray(t_true))
    slot = 3
    est_cfg = dataclasses.replace(
        REALTIME_ESTIMATOR, num_hypotheses=args.hypotheses, refine=args.refine,
        refine_iterations=args.refine_iterations,
    )  # fmt: skip
    default_cfg = dataclasses.replace(PoseEstimatorConfig(), refine=args.refine)
    estimators = [PoseEstimator(c, intr, seed=args.seed) for c in (est_cfg, default_cfg)]
    estimator = estimators[0]
    rng = np.random.default_rng(args.seed)

    def pose_with(est):
        def solve(P, valid, uv=None, seen=None):
            e = est(P0, P, valid, uv=uv, seen=seen)
            return e.R, e.t, e.inliers

        return solve

    pose_jax = pose_with(estimator)
    solvers = {
        "jax": pose_jax,
        "jax_default": pose_with(estimators[1]),
        "numpy": lambda P, valid, uv=None, seen=None: numpy_ransac_kabsch(rng, P0, P, valid),
        "cv2_affine": lambda P, valid, uv=None, seen=None: cv2_affine(P0, P, valid),
    }

    def one_pass(solve, timed: list | None, errors: list | None):
        for est in estimators:  # each pass a fresh sequence (they start from their last pose)
            est.reset()
        tracker = make_tracker(args.tracker, **tkw)
        tracker.reset(frames[0].rgb, uv0)
        pd = _ScalarPD("rotation", 0.97, 0.1, AxisServoConfig())
        for k in range(1, len(frames)):
            f = frames[k]
            t0 = time.perf_counter()
            uv, vis = tracker.step(f.rgb)
            P, valid = frame_points(f, uv, method="median", window=5)
            R, t, inl = solve(P, valid & vis, uv, vis)
            q = config_of(space, R, t)
            u, _ = pd(float(q[slot]), 1.0)
            dt = time.perf_counter() - t0
            if timed is not None:
                timed.append(dt)
            if errors is not None:
                dR = np.asarray(R) @ R_true[k].T
                errors.append(math.degrees(math.acos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))

    rows = {}
    for name, solve in solvers.items():
        one_pass(solve, None, None)  # warm-up: JIT compilation, caches
        times: list[float] = []
        errs: list[float] = []
        for _ in range(args.repeats):
            one_pass(solve, times, errs)
        rows[name] = {
            "median_ms": 1e3 * float(np.median(times)),
            "p90_ms": 1e3 * float(np.percentile(times, 90)),
            "steps": len(times),
            "median_rotation_error_deg": float(np.median(errs)),
        }
    base = rows["jax"]["median_ms"]
    for r in rows.values():
        r["ratio_vs_jax"] = r["median_ms"] / base
    # Where the time of the shipped loop goes (one extra pass, component by component).
    tracker = make_tracker(args.tracker, **tkw)
    tracker.reset(frames[0].rgb, uv0)
    estimator.reset()
    parts = {"track_ms": [], "depth_ms": [], "estimator_ms": [], "control_ms": []}
    pd = _ScalarPD("rotation", 0.97, 0.1, AxisServoConfig())
    for k in range(1, len(frames)):
        f = frames[k]
        t0 = time.perf_counter()
        uv, vis = tracker.step(f.rgb)
        t1 = time.perf_counter()
        P, valid = frame_points(f, uv, method="median", window=5)
        t2 = time.perf_counter()
        R, t, _ = pose_jax(P, valid & vis, uv, vis)
        t3 = time.perf_counter()
        q = config_of(space, R, t)
        pd(float(q[slot]), 1.0)
        t4 = time.perf_counter()
        for key, a, b in (("track_ms", t0, t1), ("depth_ms", t1, t2), ("estimator_ms", t2, t3),
                          ("control_ms", t3, t4)):  # fmt: skip
            parts[key].append(1e3 * (b - a))
    breakdown = {k: float(np.median(v)) for k, v in parts.items()}

    print(f"real-time loop step, {n_kp} keypoints, {intr.width}x{intr.height}, "
          f"tracker {args.tracker}, {args.repeats}x{len(frames) - 1} steps")  # fmt: skip
    print(f"{'pose solver':<12} {'median ms':>10} {'p90 ms':>8} {'ratio':>7} {'rot err deg':>12}")
    for name, r in rows.items():
        print(f"{name:<12} {r['median_ms']:>10.2f} {r['p90_ms']:>8.2f} {r['ratio_vs_jax']:>7.2f} "
              f"{r['median_rotation_error_deg']:>12.3f}")  # fmt: skip
    print("breakdown of the jax step (median ms):",
          ", ".join(f"{k[:-3]} {v:.2f}" for k, v in breakdown.items()))  # fmt: skip
    print(f"target <= 10 ms median: {'met' if base <= 10 else 'NOT met'} ({base:.2f} ms)")
    load_after = os.getloadavg()
    print(f"load average after: {load_after[0]:.2f} {load_after[1]:.2f} {load_after[2]:.2f}")
    out = {
        "what": "per-step compute of the RVR real-time loop (track + depth + pose estimator + "
        "control)",
        "command": "python scripts/bench_realtime.py",
        "reference": f"I_0 depth averaged over {args.still_frames} still frames",
        "keypoints": n_kp,
        "image": [intr.width, intr.height],
        "tracker": args.tracker,
        "tracker_kwargs": tkw,
        "estimator": {
            "num_hypotheses": est_cfg.num_hypotheses,
            "refine": est_cfg.refine,
            "refine_iterations": est_cfg.refine_iterations,
        },  # fmt: skip
        "rows": rows,
        "breakdown_ms": breakdown,
        "target_ms": 10.0,
        "target_met": base <= 10.0,
        "machine": {
            "processor": platform.processor(),
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "load_avg_before": load_before,
            "load_avg": load_after,
            "jax_devices": [str(d) for d in jax.devices()],
        },  # fmt: skip
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
