"""Does the colour camera's baseline explain the real windows' translation error?

    python scripts/check_depth_baseline.py [FOLDER ...] [--out results/depth_baseline.json]

Default folders: the three redkitchen windows in ../shared/data. Kinect v1's colour camera sits a
few centimetres beside its depth camera, and the folder's reference poses (KinectFusion) are the
depth camera's motion; ``experiments/relative_pose.py`` by default registers depth to colour by
a similarity and reports the colour camera's motion. Per folder this script fits the registration
twice (the similarity, and with the colour camera's centre b free: ``baseline=True`` of
``vision.camera.estimate_depth_registration``) and runs the default estimator of
``kpservo.pipeline.relpose`` four ways, each scored against the reference poses beside the fixed
SIFT baseline of the same run:

- ``similarity``: the default (the colour camera's motion);
- ``similarity, depth frame (+b)`` / ``(-b)``: the same poses taken over to the depth camera with
  the fitted b, and with b of the opposite sign (a control: a real offset should help with one
  sign on every window);
- ``baseline registration``: the depth registered with b (the poses are the depth camera's).

Writes one JSON with the fits and every variant's medians and ratios. Nothing is tuned to the
reference poses: b comes from the edges alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from kpservo.pipeline import relpose as rp
from kpservo.pipeline.relpose.windows import REPO, existing_folders, write_report


def _medians(results, refs, base_err) -> dict:
    err = rp.evaluate(results, refs)[1:]
    rot, trans = float(np.median(err[:, 0])), float(np.median(err[:, 1]))
    return {
        "rotation_median_deg": rot,
        "translation_median_m": trans,
        "rotation_ratio": rot / float(np.median(base_err[:, 0])),
        "translation_ratio": trans / float(np.median(base_err[:, 1])),
    }


def check_folder(folder_path: Path) -> dict:
    from kpservo.vision.io import read_rgbd_folder

    cfg = rp.RelativePoseConf(data_dir=str(folder_path))
    folder = read_rgbd_folder(folder_path, depth_scale=cfg.depth_scale, require_poses=True)
    frames = [folder.frame(k) for k in range(len(folder))]
    refs = [folder.relative_pose(k, 0) for k in range(len(folder))]
    base_err = rp.evaluate(rp.baseline_estimator(folder).run(frames), refs)[1:]
    est, sim_info = rp.make_estimator(cfg, folder, frames)
    sim = est.run(frames)
    cfg_b = dataclasses.replace(
        cfg, registration=dataclasses.replace(cfg.registration, baseline=True)
    )
    est_b, b_info = rp.make_estimator(cfg_b, folder, frames)
    b = est_b.registration.colour_centre
    variants = {
        "similarity": sim,
        "similarity, depth frame (+b)": [
            dict(r, T=rp.colour_to_depth_motion(r["T"], b)) for r in sim
        ],
        "similarity, depth frame (-b)": [
            dict(r, T=rp.colour_to_depth_motion(r["T"], -b)) for r in sim
        ],
        "baseline registration": est_b.run(frames),
    }
    return {
        "folder": folder_path.name,
        "similarity_fit": sim_info,
        "baseline_fit": b_info,
        "sift_baseline": {
            "rotation_median_deg": float(np.median(base_err[:, 0])),
            "translation_median_m": float(np.median(base_err[:, 1])),
        },
        "variants": {k: _medians(v, refs, base_err) for k, v in variants.items()},
    }


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("folders", nargs="*", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=REPO / "results" / "depth_baseline.json")
    args = ap.parse_args()
    folders = existing_folders(args.folders)
    if folders is None:
        return 2
    rows = []
    for f in folders:
        r = check_folder(f)
        rows.append(r)
        fit = r["baseline_fit"]["fitted"]
        print(
            f"{r['folder']}: b = ({100 * fit['bx']:.2f}, {100 * fit['by']:.2f}) cm, "
            f"s {fit['scale']}, edge cost {fit['cost']:.2f} px "
            f"(similarity {r['similarity_fit']['cost']:.2f})"
        )
        for name, v in r["variants"].items():
            print(
                f"  {name:30s} rotation {v['rotation_median_deg']:.3f} deg "
                f"({v['rotation_ratio']:.2f}x), translation "
                f"{100 * v['translation_median_m']:.2f} cm ({v['translation_ratio']:.2f}x)",
                flush=True,
            )
    write_report(
        args.out,
        "the colour camera's baseline: fitted from edges, and the default estimator's "
        "medians with and without it, against the folder's reference poses (ratios: to the "
        "SIFT baseline of the same run)",
        rows,
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
