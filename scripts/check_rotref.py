"""RotRef's pruned search against the exhaustive one on every frame of the twin's sequences.

    python scripts/check_rotref.py [--out results/rotref_twin_check.json] [--threads 1]

Records the 5 + 5 RVR+ twin sequences of ``experiments/rvr_analysis.py`` (same defaults, into a
temporary folder), builds the Reidentifier of the Table I/II analysis for each (XFeat inside the
dilated motion masks, 12 rotated references) and, frame by frame, detects once and runs both
searches on the same features: the chosen reference, the matches and the 2-D inliers must be
the same. Writes per-frame rows, the number of references the pruned search verified, and the
time of each search (the matching after detection, medians; detection is shared and reported
apart). Exits non-zero if any frame differs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="results/rotref_twin_check.json")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (rvr_analysis: 1)")
    args = ap.parse_args()
    if args.threads < 1:
        ap.error(f"--threads must be >= 1, got {args.threads}")

    import numpy as np
    import torch

    from kpservo.pipeline.rvr import AnalysisConfig, load_sequence, make_sim_sequences
    from kpservo.pipeline.rvr.analysis import _dilated_masks
    from kpservo.pipeline.rvr.tracking import Reidentifier

    torch.set_num_threads(args.threads)
    cfg = AnalysisConfig()
    load_before = os.getloadavg()
    rows, t_detect, t_ex, t_pr = [], [], [], []
    with tempfile.TemporaryDirectory(prefix="kpservo_rotref_") as tmp:
        for path in make_sim_sequences(tmp):
            frames, _, _ = load_sequence(path)
            images = np.asarray([f.rgb for f in frames])
            masks = _dilated_masks(images, cfg.mask_dilate_px)
            reid = Reidentifier("xfeat+rotref", images[0], masks[0], num_refs=cfg.num_refs,
                                matcher_kwargs={"top_k": cfg.xfeat_top_k})  # fmt: skip
            rr = reid.rotref
            for k in range(1, len(images)):
                t0 = time.perf_counter()
                feats = rr.matcher.detect(images[k], masks[k])
                t1 = time.perf_counter()
                rr.search = "exhaustive"
                a = rr.match_features(feats)
                t2 = time.perf_counter()
                rr.search = "pruned"
                b = rr.match_features(feats)
                t3 = time.perf_counter()
                t_detect.append(t1 - t0)
                t_ex.append(t2 - t1)
                t_pr.append(t3 - t2)
                same = bool(a.best == b.best and np.array_equal(a.inliers, b.inliers)
                            and np.array_equal(a.matches.idx0, b.matches.idx0)
                            and np.array_equal(a.matches.kpts1, b.matches.kpts1))  # fmt: skip
                rows.append({"sequence": Path(path).name, "frame": k, "same": same,
                             "best": int(a.best), "inliers": a.num_inliers,
                             "inliers_per_ref": a.inliers_per_ref.tolist(),
                             "match_counts": b.match_counts.tolist(),
                             "verified_refs": int((b.inliers_per_ref >= 0).sum())})  # fmt: skip
            print(f"{Path(path).name}: {len(images) - 1} frames, "
                  f"{sum(not r['same'] for r in rows if r['sequence'] == Path(path).name)} "
                  "differ", flush=True)  # fmt: skip
    n_diff = sum(not r["same"] for r in rows)
    verified = [r["verified_refs"] for r in rows]
    timed = (("detect", t_detect), ("exhaustive", t_ex), ("pruned", t_pr))
    ms = {name: 1e3 * statistics.median(ts) for name, ts in timed}
    summary = {
        "frames": len(rows),
        "frames_differing": n_diff,
        "verified_refs_mean": float(np.mean(verified)),
        "verified_refs_histogram": np.bincount(verified, minlength=cfg.num_refs + 1).tolist(),
        "median_ms": ms,
        "ratio_pruned_to_exhaustive": ms["pruned"] / ms["exhaustive"],
        "torch_threads": args.threads,
        "machine": {
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "load_average_before": list(load_before),
            "load_average_after": list(os.getloadavg()),
        },  # fmt: skip
    }
    print(f"{len(rows)} frames, {n_diff} differ; verified references per frame "
          f"{summary['verified_refs_mean']:.2f} of {cfg.num_refs}; median ms after detection "
          f"({ms['detect']:.1f} ms): exhaustive {ms['exhaustive']:.1f}, pruned "
          f"{ms['pruned']:.1f} (ratio {summary['ratio_pruned_to_exhaustive']:.3f}); load "
          f"{load_before[0]:.2f} -> {os.getloadavg()[0]:.2f}")  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    print(f"wrote {args.out}")
    return 1 if n_diff else 0


if __name__ == "__main__":
    sys.exit(main())
