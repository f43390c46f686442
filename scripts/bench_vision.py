"""Per-frame latency of the vision front end at 640×400.

    python scripts/bench_vision.py [--repeats 10] [--threads 2] [--out results/bench_vision.json]
        [--frames FILE.npz] [--save-frames FILE.npz] [--devices cpu,cuda] [--clock wall|cpu]

Rows: LK (300 points; plain, with the affine template refinement, and anchored to the first
frame), SIFT, ORB, XFeat (mutual NN), XFeat + LighterGlue, XFeat + RotRef(12). Each row is one
frame's work against a prepared reference: detect in the new frame and match (the reference's
features are computed once, as in the servo loop). Warm-up, then the median of the repeats;
SIFT (the paper's re-identification matcher) is the baseline each row is compared with.
RotRef(12) is timed twice, pruned (the default search) and exhaustive (the implementation it
replaced: a full 2-D RANSAC on all 12 references), alternating repeat by repeat so that both
see the same machine load; the ratio is printed and the two are checked to choose the same
reference with the same inliers. The PyTorch rows run on every device of ``--devices``
(default: the CPU, and CUDA when torch sees it). Frames come from ``--frames`` (an .npz of
(3, 400, 640, 3) uint8 ``frames``, e.g. written by ``--save-frames`` where MuJoCo renders), else
from the T-shape world when it renders here, else from a synthetic texture (named in the JSON).
The load average before and after the run is recorded: timings on a shared machine are noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

W, H = 640, 400
# --clock cpu: process CPU seconds (every thread) instead of wall seconds. On a machine that
# other jobs load, wall time measures the queue; with one torch thread the CPU time of a row is
# close to its wall time on a quiet machine (a quiet 2-thread run is faster still).
CLOCK = {"wall": time.perf_counter, "cpu": time.process_time}
clock = time.perf_counter


def frames_640x400(n: int = 3):
    """(source, list of (H, W, 3) uint8): T-shape renders if possible, else synthetic."""
    try:
        from kpservo.sim.explore import explore
        from kpservo.sim.tshape import TShapeConfig, TShapeWorld

        world = TShapeWorld(TShapeConfig(seed=0, width=W, height=H))
        u = explore(0, world.joint_range)
        out = [world.capture(noisy=False).rgb]
        for k in range(n - 1):
            for j in range(10):
                world.apply(u[10 * k + j])
            out.append(world.capture(noisy=False).rgb)
        world.close()
        return "tshape_render", out
    except Exception as e:  # noqa: BLE001 - fall back to synthetic frames, say so
        print(f"(T-shape render unavailable: {e}; using synthetic frames)", file=sys.stderr)
        rng = np.random.default_rng(0)
        base = cv2.resize(rng.random((H // 8, W // 8, 3)).astype(np.float32), (W, H))
        base = (base * 255).astype(np.uint8)
        out = []
        for k in range(n):
            A = cv2.getRotationMatrix2D((W / 2, H / 2), 3.0 * k, 1.0)
            A[:, 2] += (2.0 * k, 1.0 * k)
            out.append(cv2.warpAffine(base, A, (W, H), borderMode=cv2.BORDER_REFLECT))
        return "synthetic", out


def load_frames(path: Path) -> tuple[str, list]:
    """(source, frames) from an .npz written by ``--save-frames``."""
    with np.load(path, allow_pickle=False) as z:
        if "frames" not in z:
            raise ValueError(f"{path}: no 'frames' array")
        frames = z["frames"]
        source = str(z["source"]) if "source" in z else "npz"
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[1:] != (H, W, 3):
        raise ValueError(f"{path}: frames must be (n, {H}, {W}, 3) uint8, got "
                         f"{frames.shape} {frames.dtype}")  # fmt: skip
    if len(frames) < 2:
        raise ValueError(f"{path}: need at least 2 frames, got {len(frames)}")
    return f"{source} ({path.name})", list(frames)


def timeit_pair(fa, fb, repeats: int, warmup: int = 2, sync=None) -> tuple[float, float]:
    """Medians of ``fa`` and ``fb`` timed alternately (a, b, a, b, ...), seconds."""
    ta, tb = [], []
    for k in range(warmup + repeats):
        for fn, ts in ((fa, ta), (fb, tb)):
            t0 = clock()
            fn()
            if sync:
                sync()
            if k >= warmup:
                ts.append(clock() - t0)
    return statistics.median(ta), statistics.median(tb)


def timeit(fn, repeats: int, warmup: int = 2, sync=None) -> float:
    for _ in range(warmup):
        fn()
        if sync:
            sync()
    ts = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        if sync:
            sync()
        ts.append(clock() - t0)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    ap.add_argument("--out", default="results/bench_vision.json")
    ap.add_argument("--frames", type=Path, default=None, help="frames .npz (see --save-frames)")
    ap.add_argument("--save-frames", type=Path, default=None, help="write the frames used here")
    ap.add_argument("--devices", default=None, help="torch devices, e.g. cpu,cuda")
    ap.add_argument("--clock", choices=sorted(CLOCK), default="wall",
                    help="wall seconds (default) or process CPU seconds (see CLOCK)")  # fmt: skip
    args = ap.parse_args()
    global clock
    clock = CLOCK[args.clock]
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats}")

    import torch

    from kpservo.vision.matchers import make_matcher
    from kpservo.vision.rotref import RotRefMatcher
    from kpservo.vision.trackers import AnchoredLKTracker, LKTracker, seed_points

    if args.threads:
        torch.set_num_threads(args.threads)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    if args.devices:
        devices = [d.strip() for d in args.devices.split(",") if d.strip()]
        if "cuda" in devices and not torch.cuda.is_available():
            ap.error("--devices names cuda, but torch sees no CUDA device")
    if args.clock == "cpu" and "cuda" in devices:
        ap.error("--clock cpu does not see GPU time; time CUDA rows with the wall clock")
    load_before = os.getloadavg()
    source, frames = load_frames(args.frames) if args.frames else frames_640x400()
    if args.save_frames:
        args.save_frames.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(args.save_frames, frames=np.stack(frames), source=source)
    ref, cur = frames[0], frames[1]
    rows: list[dict] = []
    checks: list[dict] = []

    def add(name, device, fn, sync=None, note=""):
        t = timeit(fn, args.repeats, sync=sync)
        rows.append({"name": name, "device": device, "ms_per_frame": 1e3 * t, "note": note})
        print(f"  {name:36s} {device:5s} {1e3 * t:9.2f} ms", flush=True)

    pts = seed_points(ref, 300, min_distance=5.0)
    if len(pts) < 300:  # top up with a grid so the row always tracks 300 points
        g = np.stack(np.meshgrid(np.linspace(20, W - 20, 20), np.linspace(20, H - 20, 15)), -1)
        pts = np.concatenate([pts, g.reshape(-1, 2).astype(np.float32)])[:300]
    trackers = [("LK 300 pts", LKTracker(refine=False)),
                ("LK 300 pts + affine refine", LKTracker(refine=True)),
                ("anchored LK 300 pts", AnchoredLKTracker())]  # fmt: skip
    for name, lk in trackers:

        def lk_step(lk=lk):
            lk.reset(ref, pts)
            lk.step(cur)

        add(name, "cpu", lk_step, note="reset + one step (reset is cheap)")

    for name in ("sift", "orb"):
        m = make_matcher(name)
        f0 = m.detect(ref)
        add(name.upper(), "cpu", lambda m=m, f0=f0: m.match_features(f0, m.detect(cur)))
    for dev in devices:
        sync = torch.cuda.synchronize if dev == "cuda" else None
        for name in ("xfeat", "xfeat+lighterglue"):
            m = make_matcher(name, top_k=1024, device=dev)
            f0 = m.detect(ref)
            add(
                {"xfeat": "XFeat (MNN)", "xfeat+lighterglue": "XFeat + LighterGlue"}[name],
                dev,
                lambda m=m, f0=f0: m.match_features(f0, m.detect(cur)),
                sync,
            )
        xf = make_matcher("xfeat", top_k=1024, device=dev)
        new = RotRefMatcher(xf, num_refs=12)  # search="pruned", the default
        old = RotRefMatcher(xf, num_refs=12, search="exhaustive")
        new.set_reference(ref)
        old.set_reference(ref)
        t_old, t_new = timeit_pair(lambda old=old: old.match(cur),
                                   lambda new=new: new.match(cur), args.repeats,
                                   sync=sync)  # fmt: skip
        for frame_k, img in enumerate(frames[1:], start=1):
            a, b = old.match(img), new.match(img)
            checks.append({"device": dev, "frame": frame_k, "best_exhaustive": a.best,
                           "best_pruned": b.best, "inliers": a.num_inliers,
                           "same": bool(a.best == b.best
                                        and np.array_equal(a.inliers, b.inliers)
                                        and np.array_equal(a.matches.idx0, b.matches.idx0)),
                           "verified_refs": int((b.inliers_per_ref >= 0).sum())})  # fmt: skip
        for name, t, note in (
            ("XFeat + RotRef(12), exhaustive", t_old,
             "baseline: 12 MNN matches + a full 2-D RANSAC each"),
            ("XFeat + RotRef(12)", t_new,
             "pruned: one batched match count, 2-D RANSAC where the count can still win"),
        ):  # fmt: skip
            rows.append({"name": name, "device": dev, "ms_per_frame": 1e3 * t, "note": note})
            print(f"  {name:36s} {dev:5s} {1e3 * t:9.2f} ms", flush=True)
        rows[-1]["baseline"] = rows[-2]["name"]
        rows[-1]["ratio_to_baseline"] = t_new / t_old
        print(f"  RotRef(12) {dev}: pruned / exhaustive = {t_new / t_old:.3f} "
              f"({1e3 * t_old:.1f} -> {1e3 * t_new:.1f} ms, alternated in the same run)",
              flush=True)  # fmt: skip

    base = next(r["ms_per_frame"] for r in rows if r["name"] == "SIFT")
    for r in rows:
        r["ratio_to_sift"] = r["ms_per_frame"] / base
    print(f"\n{'row':36s} {'dev':5s} {'ms/frame':>10s} {'× SIFT':>8s}")
    for r in rows:
        print(
            f"{r['name']:36s} {r['device']:5s} {r['ms_per_frame']:10.2f} {r['ratio_to_sift']:8.2f}"
        )
    same = all(c["same"] for c in checks)
    print(f"RotRef pruned vs exhaustive on {len(checks)} frame(s): "
          f"{'same reference and inliers' if same else 'DIFFERENT'}")  # fmt: skip
    load_after = os.getloadavg()
    print(f"load average before {load_before[0]:.2f}, after {load_after[0]:.2f}")
    try:
        import jax

        jax_devices = [str(d) for d in jax.devices()]
    except Exception:  # noqa: BLE001
        jax_devices = []
    out = {
        "benchmark": "vision per-frame latency, 640x400",
        "frames": source,
        "repeats": args.repeats,
        "clock": args.clock,
        "machine": {
            "processor": platform.processor(),
            "platform": platform.platform(),
            "cpu_count": __import__("os").cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "jax_devices": jax_devices,
            "torch": torch.__version__,
            "load_average_before": list(load_before),
            "load_average_after": list(load_after),
        },
        "baseline": "SIFT",
        "rows": rows,
        "rotref_checks": checks,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
