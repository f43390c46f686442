"""Per-frame latency of the vision front end at 640×400.

    python scripts/bench_vision.py [--repeats 10] [--out results/bench_vision.json]

Rows: LK (300 points; plain and with the affine template refinement), SIFT, ORB, XFeat
(mutual NN), XFeat + LighterGlue, XFeat + RotRef(12). Each row is one frame's work against a
prepared reference: detect in the new frame and match (the reference's features are computed
once, as in the servo loop). Warm-up, then the median of the repeats; SIFT (the paper's
re-identification matcher) is the baseline each row is compared with. When torch sees CUDA,
the PyTorch rows are measured on the GPU too. Frames come from the T-shape world when it
renders here, else from a synthetic texture (named in the JSON).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

W, H = 640, 400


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


def timeit(fn, repeats: int, warmup: int = 2, sync=None) -> float:
    for _ in range(warmup):
        fn()
        if sync:
            sync()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if sync:
            sync()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    ap.add_argument("--out", default="results/bench_vision.json")
    args = ap.parse_args()

    import torch

    from kpservo.vision.matchers import make_matcher
    from kpservo.vision.rotref import RotRefMatcher
    from kpservo.vision.trackers import LKTracker, seed_points

    if args.threads:
        torch.set_num_threads(args.threads)
    source, frames = frames_640x400()
    ref, cur = frames[0], frames[1]
    rows: list[dict] = []

    def add(name, device, fn, sync=None, note=""):
        t = timeit(fn, args.repeats, sync=sync)
        rows.append({"name": name, "device": device, "ms_per_frame": 1e3 * t, "note": note})
        print(f"  {name:28s} {device:5s} {1e3 * t:9.2f} ms", flush=True)

    pts = seed_points(ref, 300, min_distance=5.0)
    if len(pts) < 300:  # top up with a grid so the row always tracks 300 points
        g = np.stack(np.meshgrid(np.linspace(20, W - 20, 20), np.linspace(20, H - 20, 15)), -1)
        pts = np.concatenate([pts, g.reshape(-1, 2).astype(np.float32)])[:300]
    for refine in (False, True):
        lk = LKTracker(refine=refine)

        def lk_step(lk=lk):
            lk.reset(ref, pts)
            lk.step(cur)

        add(
            f"LK 300 pts{' + affine refine' if refine else ''}",
            "cpu",
            lk_step,
            note="reset + one step (reset is cheap)",
        )

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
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
        rr = RotRefMatcher(make_matcher("xfeat", top_k=1024, device=dev), num_refs=12)
        rr.set_reference(ref)
        add(
            "XFeat + RotRef(12)",
            dev,
            lambda rr=rr: rr.match(cur),
            sync,
            note="12 MNN matches + 2-D RANSAC each",
        )

    base = next(r["ms_per_frame"] for r in rows if r["name"] == "SIFT")
    for r in rows:
        r["ratio_to_sift"] = r["ms_per_frame"] / base
    print(f"\n{'row':30s} {'dev':5s} {'ms/frame':>10s} {'× SIFT':>8s}")
    for r in rows:
        print(
            f"{r['name']:30s} {r['device']:5s} {r['ms_per_frame']:10.2f} {r['ratio_to_sift']:8.2f}"
        )
    try:
        import jax

        jax_devices = [str(d) for d in jax.devices()]
    except Exception:  # noqa: BLE001
        jax_devices = []
    out = {
        "benchmark": "vision per-frame latency, 640x400",
        "frames": source,
        "repeats": args.repeats,
        "machine": {
            "processor": platform.processor(),
            "platform": platform.platform(),
            "cpu_count": __import__("os").cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "jax_devices": jax_devices,
        },
        "baseline": "SIFT",
        "rows": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
