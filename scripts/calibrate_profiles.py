"""Measure the keypoint-level tracker profiles from the real trackers and matchers.

Renders T-shape excitation sequences with ground truth (TShapeWorld, the pipeline's world
``--world``, default conf/world/tshape_oakd.yaml, the stereo depth camera; plane orientation
drawn per seed),
runs every method on them and scores each report against the true projection of its body point
(kpservo.pipeline.profiles). Writes conf/profile/<name>.yaml (TrackerProfile fields with a
comment header: command, date, sample counts) and results/tracker_profiles.json.

    python scripts/calibrate_profiles.py                      # all methods, a few minutes here
    python scripts/calibrate_profiles.py --methods lk,lk_anchored --seeds 3 --frames 60

Methods: lk (LKTracker, frame to frame), lk_anchored (AnchoredLKTracker, the pipeline's
default), sift (per-frame matching against I_0), xfeat (XFeat + mutual NN against I_0),
xfeat_rotref (XFeat inside RotRefMatcher, 12 references). Matchers are scored every
--matcher-stride-th frame (XFeat every --xfeat-stride-th: slow on a CPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from kpservo.pipeline import profiles  # noqa: E402

METHODS = ("lk", "lk_anchored", "sift", "xfeat", "xfeat_rotref")


def make_probe(name: str, args):
    if name == "lk":
        from kpservo.vision.trackers import LKTracker

        return profiles.TrackerProbe(name, LKTracker(), args.spacing)
    if name == "lk_anchored":
        from kpservo.vision.trackers.anchored import AnchoredLKTracker

        return profiles.TrackerProbe(name, AnchoredLKTracker(), args.spacing)
    if name == "sift":
        from kpservo.vision.matchers import make_matcher

        return profiles.MatcherProbe(name, make_matcher("sift"), args.matcher_stride)
    if name == "xfeat":
        from kpservo.vision.matchers import make_matcher

        return profiles.MatcherProbe(name, make_matcher("xfeat"), args.xfeat_stride)
    if name == "xfeat_rotref":
        from kpservo.vision.matchers import make_matcher
        from kpservo.vision.rotref import RotRefMatcher

        rr = RotRefMatcher(make_matcher("xfeat"), num_refs=12)
        return profiles.RotRefProbe(name, rr, args.xfeat_stride)
    raise ValueError(f"unknown method {name!r}; use some of {METHODS}")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--world", default="tshape_oakd", help="a conf/world/ config (the depth)")
    ap.add_argument("--seeds", type=int, default=3, help="sequences (plane orientations)")
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--frames", type=int, default=60, help="excitation steps per sequence")
    ap.add_argument("--spacing", type=int, default=4, help="tracker seed grid, pixels")
    ap.add_argument("--matcher-stride", type=int, default=3)
    ap.add_argument("--xfeat-stride", type=int, default=6)
    ap.add_argument("--outlier-px", type=float, default=3.0)
    ap.add_argument("--conf-dir", type=Path, default=ROOT / "conf/profile")
    ap.add_argument("--out", type=Path, default=ROOT / "results/tracker_profiles.json")
    args = ap.parse_args()
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS:
            ap.error(f"unknown method {m!r}; use some of {METHODS}")

    import torch

    torch.set_num_threads(1)  # shared 2-core machine: XFeat gains little from more
    from kpservo.pipeline.appconfig import world_config
    from kpservo.sim.explore import ExploreConfig, explore
    from kpservo.sim.tshape import TShapeWorld

    records: dict[str, list] = {m: [] for m in methods}
    timing: dict[str, float] = {m: 0.0 for m in methods}
    t_start = time.perf_counter()
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    for seed in seeds:
        cfg = world_config(args.world, seed=seed)
        with TShapeWorld(cfg) as world:
            commands = explore(seed, world.joint_range, np.zeros(3),
                               ExploreConfig(steps=args.frames, dt_s=cfg.dt_s))  # fmt: skip
            probes = [_Timed(make_probe(m, args), timing) for m in methods]
            recs = profiles.record_profile_sequence(
                world, commands, probes, rng=np.random.default_rng([seed, 0xCA1])
            )
        for m, r in recs.items():
            records[m].append(r)
        print(f"seed {seed}: {time.perf_counter() - t_start:.0f} s", flush=True)

    cmd = "python scripts/calibrate_profiles.py " + " ".join(sys.argv[1:])
    today = datetime.date.today().isoformat()
    summary = {
        "command": cmd.strip(),
        "date": today,
        "seeds": seeds,
        "frames_per_sequence": args.frames,
        "world": {"name": args.world, **dataclasses.asdict(world_config(args.world))},
        "depth_sampling": {"method": "median", "window": 5},
        "outlier_px": args.outlier_px,
        "machine": {"processor": platform.processor(), "machine": platform.machine()},
        "profiles": {},
    }
    args.conf_dir.mkdir(parents=True, exist_ok=True)
    noise = world_config(args.world).depth_noise()
    stereo = (noise.focal_px, noise.baseline_m, noise.corr_px) if noise.kind == "stereo" else None
    depth_words = (
        f"stereo depth, sigma_d {noise.disparity_sigma_px:g} px, {noise.corr_px:g} px, "
        f"{100 * noise.static_fraction:.0f} % static, bias {100 * noise.scale_bias:g} %, "
        f"holes {100 * noise.hole_rate:g} %"
        if stereo else f"{100 * noise.sigma_rel:g} % {noise.kind} depth noise"
    )  # fmt: skip
    rows = []
    for m in methods:
        est = profiles.estimate_profile(records[m], outlier_px=args.outlier_px, stereo=stereo)
        st = est.stats
        header = [
            f'Tracker profile "{m}", measured (not guessed) against rendered ground truth.',
            f"command: {cmd.strip()}",
            f"date: {today}; T-shape world conf/world/{args.world}.yaml ({depth_words}), "
            "5x5 median depth sampling",
            f"samples: {st['num_sequences']} sequences (seeds {seeds[0]}..{seeds[-1]}), "
            f"{st['num_scored_frames']} scored frames (every {st['stride_steps']} steps), "
            f"{st['num_point_frames_in_view']} point-frames in view, {st['num_reports']} reports "
            f"({st['num_outliers']} outliers > {args.outlier_px:g} px), "
            f"{st['mean_reports_per_frame']:.0f} reports/frame",
            f"pixel bias {st['pixel_bias_px'][0]:+.3f}, {st['pixel_bias_px'][1]:+.3f} px; "
            f"inlier p90 {st['pixel_p90_inliers_px']:.2f} px; runs of >= 2 missing frames "
            f"{st['per_frame']['num_bursts']} (mean {st['per_frame']['mean_burst_frames']:.1f} "
            "scored frames)",
        ]
        (args.conf_dir / f"{m}.yaml").write_text(profiles.profile_yaml(m, est, header))
        summary["profiles"][m] = {"profile": est.profile_fields(), "stats": st,
                                  "seconds": timing[m]}  # fmt: skip
        p = est.profile_fields()
        rows.append(
            f"| {m} | {p['pixel_sigma_px']:.3f} | {p['outlier_rate']:.4f} | "
            f"{p['dropout_rate']:.4f} | {p['burst_start_rate']:.4f} | {p['burst_end_rate']:.3f} | "
            f"{p['depth_sigma_rel']:.4f} | {p['depth_disparity_sigma_px']:.3f} | "
            f"{p['depth_static_fraction']:.2f} | {st['mean_reports_per_frame']:.0f} | "
            f"{st['num_reports']} | {timing[m]:.0f} |"
        )
    summary["wall_s"] = time.perf_counter() - t_start
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2))
    print("| method | σ px | outliers | dropout | burst start | burst end | depth σ/z | σ_d px | "
          "static | reports/frame | reports | s |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    print("\n".join(rows))
    print(f"wrote {args.out} and {len(methods)} profiles in {args.conf_dir}")


class _Timed:
    """Wraps a probe, adding the seconds it spends to ``timing[name]``."""

    def __init__(self, probe, timing: dict):
        self._p = probe
        self._t = timing
        self.name = probe.name
        self.stride = probe.stride

    def start(self, rgb, mask):
        t0 = time.perf_counter()
        try:
            return self._p.start(rgb, mask)
        finally:
            self._t[self.name] += time.perf_counter() - t0

    def observe(self, rgb):
        t0 = time.perf_counter()
        try:
            return self._p.observe(rgb)
        finally:
            self._t[self.name] += time.perf_counter() - t0


if __name__ == "__main__":
    main()
