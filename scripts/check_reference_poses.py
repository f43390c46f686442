"""Do a folder's reference poses agree with its own depth? Two checks that use no estimator of ours.

    python scripts/check_reference_poses.py [FOLDER ...] [--out results/reference_poses.json]

Default folders: the three redkitchen windows in ../shared/data. For each folder:

1. Registration as ``experiments/relative_pose.py`` fits it (depth -> colour similarity from the
   sequence's own edges, gated), then SIFT matches frame 0 <-> frame k (every ``--step``-th k)
   and the registered depth at both keypoint sets.
2. **Rigidity vs depth focal length.** The matched points are back-projected with a grid of depth
   focal lengths f_d (the colour one is s·f_d), and the rigid fit's residual RMS over the inliers
   of a RANSAC-KU fit at the folder's f_d is summed over frames. A wrong focal length scales the
   lateral coordinates, which no rigid motion undoes once the camera turns, so the minimum is a
   self-calibration of f_d from the data alone.
3. **Rotation scale.** The median over frames of |rotation of the rigid fit| / |rotation of the
   reference pose|, at each f_d. A 3-D rigid fit on the reference's own depth and intrinsics
   should give 1; less means the reference poses turn more than the depth does.

Writes one JSON (per folder: the f_d grid, the normalised rigidity curve, its minimum and the
rotation-scale curve) and a plot beside it (``.png``). No ground truth is used to pick anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from kpservo.pipeline.relpose.windows import REPO, existing_folders, write_report


def _rotation_angle(R: np.ndarray) -> float:
    from kpservo.geometry.so3 import log_np

    return float(np.linalg.norm(log_np(R)))


def _points(reg, depth_intr, f_d: float, uv0, z0, uv1, z1):
    """Matched keypoints of frames 0 and k back-projected with depth focal length f_d (the
    colour one is the registration's s·f_d) -> (P (M, 3), Q (M, 3))."""
    from kpservo.vision.camera import back_project

    intr = reg.colour_intrinsics(dataclasses.replace(depth_intr, fx=f_d, fy=f_d))
    return back_project(uv0, z0, intr)[0], back_project(uv1, z1, intr)[0]


def check_folder(folder_path: Path, focal_grid: np.ndarray, step: int, seed: int) -> dict:
    import jax
    import jax.numpy as jnp

    from kpservo.geometry import kabsch_umeyama, ransac_kabsch
    from kpservo.vision.camera import estimate_depth_registration, sample_depth
    from kpservo.vision.io import read_rgbd_folder
    from kpservo.vision.matchers import make_matcher

    folder = read_rgbd_folder(folder_path, require_poses=True)
    frames = [folder.frame(k) for k in range(len(folder))]
    pick = np.unique(np.linspace(0, len(frames) - 1, 5).round().astype(int))
    reg, fit = estimate_depth_registration(
        [frames[i].rgb for i in pick], [frames[i].depth for i in pick], folder.intrinsics
    )
    d_intr = folder.intrinsics
    matcher = make_matcher("sift", ratio=0.8)
    f0 = matcher.detect(frames[0].rgb)
    z0_map = reg.warp_depth(frames[0].depth, d_intr)
    key = jax.random.key(seed)
    rigidity = np.zeros(len(focal_grid))
    scales, used = [], []
    for k in range(step, len(frames), step):
        m = matcher.match_features(f0, matcher.detect(frames[k].rgb))
        zk_map = reg.warp_depth(frames[k].depth, d_intr)
        za, va = sample_depth(z0_map, m.kpts0, min_depth=0.3, max_depth=4.0)
        zb, vb = sample_depth(zk_map, m.kpts1, min_depth=0.3, max_depth=4.0)
        ok = va & vb
        ref_angle = _rotation_angle(folder.relative_pose(k, 0)[:3, :3])
        if ok.sum() < 20 or ref_angle < np.radians(0.5):
            continue  # too few points, or too little turn for a scale

        matched = (m.kpts0[ok], za[ok], m.kpts1[ok], zb[ok])
        P, Q = _points(reg, d_intr, d_intr.fx, *matched)
        r = ransac_kabsch(
            jax.random.fold_in(key, k), jnp.asarray(P), jnp.asarray(Q),
            jnp.ones(len(P), bool), num_hypotheses=512, threshold=0.03,
        )  # fmt: skip
        if not bool(r.ok):
            continue
        inl = np.asarray(r.inliers)
        row = []
        for i, f_d in enumerate(focal_grid):
            P, Q = _points(reg, d_intr, float(f_d), *matched)
            fit_k = kabsch_umeyama(jnp.asarray(P[inl]), jnp.asarray(Q[inl]))
            R, t = np.asarray(fit_k.R, np.float64), np.asarray(fit_k.t, np.float64)
            res = np.linalg.norm(P[inl] @ R.T + t - Q[inl], axis=1)
            rigidity[i] += float(np.sqrt(np.mean(res**2)))
            row.append(_rotation_angle(R) / ref_angle)
        scales.append(row)
        used.append(int(folder.ids[k]))
    if not used:
        raise ValueError(f"{folder_path}: no frame had enough matches and turn to check")
    scales = np.asarray(scales)
    curve = rigidity / rigidity.min()
    i_min = int(np.argmin(rigidity))
    i_folder = int(np.argmin(np.abs(focal_grid - d_intr.fx)))
    return {
        "folder": folder_path.name,
        "registration": {
            "scale": reg.scale,
            "du": reg.du,
            "dv": reg.dv,
            "accepted": fit["accepted"],
        },
        "folder_focal_px": d_intr.fx,
        "frames_used": used,
        "focal_grid_px": focal_grid.tolist(),
        "rigidity_rms_normalised": curve.tolist(),
        "self_calibrated_focal_px": float(focal_grid[i_min]),
        "rotation_scale_median": np.median(scales, axis=0).tolist(),
        "rotation_scale_at_folder_focal": float(np.median(scales[:, i_folder])),
        "rotation_scale_at_self_calibrated_focal": float(np.median(scales[:, i_min])),
    }


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    for r in rows:
        (line,) = a.plot(r["focal_grid_px"], r["rigidity_rms_normalised"], label=r["folder"])
        a.axvline(r["self_calibrated_focal_px"], color=line.get_color(), ls=":")
        b.plot(r["focal_grid_px"], r["rotation_scale_median"], label=r["folder"])
    a.axvline(rows[0]["folder_focal_px"], color="k", lw=0.8)
    a.set(xlabel="depth focal length f_d (px)", ylabel="rigid-fit residual / minimum",
          title="rigidity (minimum: self-calibrated f_d)")  # fmt: skip
    b.axhline(1.0, color="k", lw=0.8)
    b.set(xlabel="depth focal length f_d (px)", ylabel="|R_fit| / |R_reference| (median)",
          title="rotation of the rigid fit vs the reference poses")  # fmt: skip
    a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("folders", nargs="*", type=Path, default=None)
    ap.add_argument("--focal-min", type=float, default=480.0)
    ap.add_argument("--focal-max", type=float, default=660.0)
    ap.add_argument("--focal-step", type=float, default=15.0)
    ap.add_argument("--step", type=int, default=2, help="check every step-th frame against frame 0")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "results" / "reference_poses.json")
    args = ap.parse_args()
    folders = existing_folders(args.folders)
    if folders is None:
        return 2
    if not (args.focal_min < args.focal_max and args.focal_step > 0 and args.step >= 1):
        ap.error("need focal-min < focal-max, focal-step > 0, step >= 1")
    grid = np.arange(args.focal_min, args.focal_max + 1e-9, args.focal_step)
    rows = []
    for f in folders:
        r = check_folder(f, grid, args.step, args.seed)
        rows.append(r)
        print(
            f"{r['folder']}: self-calibrated f_d {r['self_calibrated_focal_px']:.0f} px "
            f"(folder {r['folder_focal_px']:.0f}); rotation scale of the rigid fit "
            f"{r['rotation_scale_at_folder_focal']:.3f} at the folder's f_d, "
            f"{r['rotation_scale_at_self_calibrated_focal']:.3f} at the self-calibrated one "
            f"({len(r['frames_used'])} frames)",
            flush=True,
        )
    write_report(
        args.out,
        "rigidity self-calibration of the depth focal length and rotation scale of a "
        "3-D rigid fit against the folder's reference poses",
        rows,
    )
    plot(rows, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
