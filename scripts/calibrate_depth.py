"""Calibrate a stereo depth camera's noise from still frames of a textured plane.

Records (or reads) N depth frames of a still, flat, textured target, fits the sim's stereo
depth model to them (kpservo.vision.depthcal: σ_d, the static/jitter split, the correlation
length, the hole rate, and the scale bias when the true distance is given) and writes

    OUT/world/NAME.yaml           a world config (conf/world style, fields of WorldConf)
    OUT/profile/NAME_depth.yaml   the TrackerProfile stereo fields (the depth section)
    results/depthcal_NAME.json    every figure, its jackknife error, the masks and checks

Point the camera at a flat textured target (a printed poster on a rigid board, the IR
projector as it will be used) that fills the view, 0.5–2 m away, camera and target still:

    python scripts/calibrate_depth.py --oakd --frames 60 --plane-distance-m 1.00 --name oakd
    python scripts/calibrate_depth.py --folder runs/plane_rec --name oakd   # a recording
    python scripts/calibrate_depth.py --sim --plane-distance-m 1.0         # the sim camera

--out-dir conf drops the two files straight into the Hydra groups (world=NAME). The
disparity is in the depth image's pixels (f = its fx), as the sim's model uses it; the sim
world's own camera has its own f, so the same σ_d gives there σ_z = z² σ_d/(f_world b).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import platform
import shlex
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from kpservo.pipeline.progress import Progress  # noqa: E402
from kpservo.vision import depthcal  # noqa: E402

PROG = "calibrate_depth"


class CliError(Exception):
    """A bad argument or source, reported as one line and exit status 2."""


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--oakd", action="store_true", help="a live OAK-D (needs depthai)")
    src.add_argument("--folder", type=Path, help="a kpservo recording or an RGB-D folder")
    src.add_argument("--sim", action="store_true", help="the simulated stereo camera")
    ap.add_argument("--frames", type=int, default=30, help="depth frames to fit (default 30)")
    ap.add_argument("--first", type=int, default=0, help="--folder: skip this many frames")
    ap.add_argument("--warmup", type=int, default=10, help="--oakd: frames dropped first")
    ap.add_argument("--baseline-m", type=float, default=0.075, help="stereo baseline b")
    ap.add_argument(
        "--plane-distance-m",
        type=float,
        default=None,
        help="true depth of the plane at the image centre (measured); gives the scale bias",
    )
    ap.add_argument("--depth-scale", type=float, default=1e-3, help="RGB-D folder: m per unit")
    ap.add_argument(
        "--allow-drift", action="store_true", help="remove each frame's plane (slow drift)"
    )
    ap.add_argument(
        "--max-corr-ratio",
        type=float,
        default=1.5,
        help="refuse static/jitter correlation lengths further apart than this",
    )
    ap.add_argument("--name", default="depthcal", help="config file names (default depthcal)")
    ap.add_argument("--out-dir", type=Path, default=ROOT / "results" / "depthcal")
    ap.add_argument("--json", type=Path, default=None, help="default results/depthcal_NAME.json")
    ap.add_argument("--record", type=Path, default=None, help="also record the frames here")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int, default=640, help="--oakd/--sim image width")
    ap.add_argument("--height", type=int, default=400, help="--oakd/--sim image height")
    oak = ap.add_argument_group("--oakd")
    oak.add_argument("--fps", type=float, default=10.0)
    oak.add_argument("--preset", default="DEFAULT", help="StereoDepth preset")
    oak.add_argument("--ir-projector", type=float, default=0.0, help="dot projector, [0, 1]")
    oak.add_argument("--device-id", default=None)
    sim = ap.add_argument_group("--sim (defaults: conf/world/tshape_oakd.yaml)")
    sim.add_argument("--sim-sigma-px", type=float, default=0.1, help="σ_d, disparity px")
    sim.add_argument("--sim-corr-px", type=float, default=6.0)
    sim.add_argument("--sim-static", type=float, default=0.7, help="static share s")
    sim.add_argument("--sim-scale-bias", type=float, default=0.005)
    sim.add_argument("--sim-hole-rate", type=float, default=0.05)
    sim.add_argument("--sim-flying-px", type=int, default=3)
    sim.add_argument("--sim-distance-m", type=float, default=1.0)
    sim.add_argument("--sim-tilt-deg", type=float, default=10.0)
    sim.add_argument("--sim-fovy-deg", type=float, default=35.0)
    sim.add_argument("--sim-no-post", action="store_true", help="no box on the plane")
    sim.add_argument("--sim-drift-m", type=float, default=0.0, help="plane motion per frame")
    args = ap.parse_args(argv)
    check_args(args)
    return args


def check_args(a: argparse.Namespace) -> None:
    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise CliError(msg)

    need(a.frames >= 1, f"--frames must be >= 1, got {a.frames}")
    need(a.width >= 32 and a.height >= 32, f"image {a.width}x{a.height} too small")
    need(a.first >= 0 and a.warmup >= 0, "--first and --warmup must be >= 0")
    need(0 < a.baseline_m < 1, f"--baseline-m must lie in (0, 1) m, got {a.baseline_m}")
    need(a.plane_distance_m is None or 0.05 < a.plane_distance_m < 20,
         f"--plane-distance-m must lie in (0.05, 20) m, got {a.plane_distance_m}")  # fmt: skip
    need(a.depth_scale > 0, f"--depth-scale must be > 0, got {a.depth_scale}")
    need(a.max_corr_ratio >= 1, f"--max-corr-ratio must be >= 1, got {a.max_corr_ratio}")
    need(a.name.replace("_", "").replace("-", "").isalnum(),
         f"--name must be letters, digits, '_' or '-', got {a.name!r}")  # fmt: skip
    for k in ("sim_sigma_px", "sim_corr_px", "sim_distance_m", "sim_fovy_deg"):
        v = getattr(a, k)
        need(math.isfinite(v) and v > 0, f"--{k.replace('_', '-')} must be > 0, got {v}")
    need(0 <= a.sim_static <= 1, f"--sim-static must lie in [0, 1], got {a.sim_static}")
    need(0 <= a.sim_hole_rate < 1, f"--sim-hole-rate must lie in [0, 1), got {a.sim_hole_rate}")
    if a.folder is not None:
        need(a.folder.is_dir(), f"--folder {a.folder}: no such directory")
    if a.record is not None and a.record.exists() and any(a.record.iterdir()):
        raise CliError(f"--record {a.record}: exists and is not empty")


# -- sources ---------------------------------------------------------------------------------


def sim_noise(a):
    from kpservo.sim.render import DepthNoise

    return DepthNoise(
        kind="stereo",
        corr_px=a.sim_corr_px,
        hole_rate=a.sim_hole_rate,
        disparity_sigma_px=a.sim_sigma_px,
        baseline_m=a.baseline_m,
        focal_px=1.0,  # StillPlaneCamera puts its own fx here
        static_fraction=a.sim_static,
        scale_bias=a.sim_scale_bias,
        flying_px=a.sim_flying_px,
    )


def open_live(a):
    """-> (source with intrinsics/capture/close, description, depth quantum m, truth)."""
    if a.sim:
        from kpservo.sim.plane import StillPlaneCamera

        try:
            cam = StillPlaneCamera(
                sim_noise(a), width=a.width, height=a.height, fovy_deg=a.sim_fovy_deg,
                distance_m=a.sim_distance_m, tilt_deg=a.sim_tilt_deg, seed=a.seed,
                post=not a.sim_no_post, drift_m_per_frame=a.sim_drift_m,
            )  # fmt: skip
        except ValueError as e:
            raise CliError(f"--sim: {e}") from e
        truth = {
            "sigma_d_px": a.sim_sigma_px,
            "static_fraction": a.sim_static,
            "corr_px": a.sim_corr_px,
            "hole_rate": a.sim_hole_rate,
            "scale_bias": a.sim_scale_bias,
        }
        desc = (
            f"simulated stereo camera (sim.plane.StillPlaneCamera): plane at "
            f"{a.sim_distance_m} m, tilt {a.sim_tilt_deg} deg, fovy {a.sim_fovy_deg} deg"
            f"{', a box on it' if not a.sim_no_post else ''}, seed {a.seed}"
        )
        return cam, desc, 0.0, truth
    from kpservo.hardware.oakd import OakDCamera, OakDError

    try:
        cam = OakDCamera(a.width, a.height, a.fps, device_id=a.device_id, preset=a.preset,
                         ir_projector=a.ir_projector)  # fmt: skip
    except OakDError as e:
        raise CliError(f"--oakd: {e}") from e
    desc = (f"OAK-D {a.width}x{a.height} @ {a.fps} fps, preset {a.preset}, IR projector "
            f"{a.ir_projector}")  # fmt: skip
    return cam, desc, 1e-3, None  # depth arrives as uint16 millimetres


def capture(a, progress) -> tuple[np.ndarray, object, str, float, dict | None]:
    """-> (depths (N, H, W) float32 m, intrinsics, description, depth quantum, truth)."""
    if a.folder is not None:
        return read_folder(a, progress)
    cam, desc, quantum, truth = open_live(a)
    rec = None
    try:
        if a.record is not None:
            from kpservo.hardware.recording import Recorder

            rec = Recorder(a.record, cam.intrinsics, meta={"what": "depth calibration",
                                                            "source": desc})  # fmt: skip
        warm = a.warmup if a.oakd else 0
        depths = []
        for k in range(warm + a.frames):
            try:
                frame = cam.capture()
            except (RuntimeError, TimeoutError) as e:  # OakDError, OakDTimeout
                raise CliError(f"capture of frame {k}: {e}") from e
            if k >= warm:
                depths.append(frame.depth)
                if rec is not None:
                    rec.add_frame(frame)
            progress("frames", k + 1, warm + a.frames)
        intr = cam.intrinsics
    finally:
        if rec is not None:
            rec.close()
        cam.close()
    return np.stack(depths), intr, desc, quantum, truth


def read_folder(a, progress):
    d = a.folder
    if (d / "manifest.json").is_file():
        from kpservo.hardware.replay import RecordingError, ReplaySource
        from kpservo.rgbd import DEPTH_SCALE_M

        try:
            src = ReplaySource(d)
        except RecordingError as e:
            raise CliError(f"--folder: {e}") from e
        n_all, frame, intr, quantum = len(src), src.frame, src.intrinsics, DEPTH_SCALE_M
        kind = "kpservo recording"
    elif (d / "camera-intrinsics.txt").is_file():
        from kpservo.vision.io import read_rgbd_folder

        try:
            f = read_rgbd_folder(d, depth_scale=a.depth_scale)
        except (FileNotFoundError, ValueError) as e:
            raise CliError(f"--folder: {e}") from e
        n_all, frame, intr, quantum = len(f), f.frame, f.intrinsics, a.depth_scale
        kind = "RGB-D folder"
    else:
        raise CliError(
            f"--folder {d}: neither a kpservo recording (manifest.json) nor an RGB-D folder "
            "(camera-intrinsics.txt + frame-NNNNNN.depth.png)"
        )
    idx = list(range(a.first, min(n_all, a.first + a.frames)))
    if not idx:
        raise CliError(f"--folder {d}: {n_all} frames, none after --first {a.first}")
    if len(idx) < a.frames:
        print(f"{PROG}: note: {d} holds {len(idx)} frames after --first, not {a.frames}",
              file=sys.stderr)  # fmt: skip
    depths = []
    for j, i in enumerate(idx):
        try:
            depths.append(frame(i).depth)
        except (OSError, ValueError) as e:
            raise CliError(f"--folder: frame {i}: {e}") from e
        progress("frames", j + 1, len(idx))
    return np.stack(depths), intr, f"{kind} {d} (frames {idx[0]}..{idx[-1]})", quantum, None


# -- outputs ---------------------------------------------------------------------------------


def fmt(x: float) -> str:
    return f"{x:.4g}"


def pm(cal, key: str, value: float) -> str:
    if not math.isfinite(value):
        return "not measured"
    se = cal.se.get(key, float("nan"))
    return f"{fmt(value)} ± {se:.2g}" if math.isfinite(se) else fmt(value)


def header(cal, a, desc: str, command: str, what: str) -> list[str]:
    beta = (f"{pm(cal, 'scale_bias', cal.scale_bias)} (against --plane-distance-m "
            f"{a.plane_distance_m} m)" if cal.scale_bias is not None else
            "not measured (no --plane-distance-m): written as 0")  # fmt: skip
    p = cal.plane
    return [
        f"# {what}, measured (not guessed) by scripts/calibrate_depth.py.",
        f"# command: {command}",
        f"# date: {datetime.datetime.now(datetime.UTC).strftime('%Y-%m-%d %H:%M UTC')}; "
        f"source: {desc}",
        f"# N = {cal.num_frames} still frames; plane at {fmt(p['z_principal_m'])} m "
        f"(z {fmt(p['z_min_m'])}..{fmt(p['z_max_m'])} m), tilt {p['tilt_deg']:.1f} deg; "
        f"f = {fmt(cal.focal_px)} px (depth image fx), b = {cal.baseline_m} m",
        f"# fitted (± jackknife standard error over image tiles): sigma_d "
        f"{pm(cal, 'sigma_d_px', cal.sigma_d_px)} px (sigma_z/z at 1 m "
        f"{100 * cal.sigma_z_rel_at_1m:.3g} %), static share "
        f"{pm(cal, 'static_fraction', cal.static_fraction)},",
        f"#   correlation length {pm(cal, 'corr_px', cal.corr_px)} px (static "
        f"{pm(cal, 'corr_static_px', cal.corr_static_px)}, jitter "
        f"{pm(cal, 'corr_jitter_px', cal.corr_jitter_px)}), uncorrelated share "
        f"{fmt(cal.white_share)}, holes {pm(cal, 'hole_rate', cal.hole_rate)}",
        f"# scale bias: {beta}",
        f"# masked: {100 * (1 - cal.masks['used_readings_share']):.2g} % of the readings "
        f"(off-plane + edge band, flying pixels, outliers); flying-pixel band not measured "
        "(the model's default 3 px)",
        "# Model: kpservo/sim/render.py (DepthNoise, kind stereo); fit: kpservo/vision/depthcal.py",
    ]


def world_fields(cal) -> dict:
    return {
        "name": "tshape",
        "depth_noise_kind": "stereo",
        "depth_corr_px": float(fmt(cal.corr_px)),
        "depth_hole_rate": float(fmt(cal.hole_rate)),
        "depth_disparity_sigma_px": float(fmt(cal.sigma_d_px)),
        "depth_baseline_m": cal.baseline_m,
        "depth_static_fraction": float(fmt(cal.static_fraction)),
        "depth_scale_bias": float(fmt(cal.scale_bias)) if cal.scale_bias is not None else 0.0,
        "depth_flying_px": 3,
        "depth_subpixel_bits": None,
    }


def profile_fields(cal) -> dict:
    return {
        "depth_disparity_sigma_px": float(fmt(cal.sigma_d_px)),
        "depth_baseline_m": cal.baseline_m,
        "depth_static_fraction": float(fmt(cal.static_fraction)),
        "depth_stereo_corr_px": float(fmt(cal.corr_px)),
        "depth_scale_bias": float(fmt(cal.scale_bias)) if cal.scale_bias is not None else 0.0,
    }


def write_yaml(path: Path, head: list[str], fields: dict) -> None:
    import yaml

    path.parent.mkdir(parents=True, exist_ok=True)
    body = yaml.safe_dump(fields, sort_keys=False, default_flow_style=False)
    path.write_text("\n".join(head) + "\n" + body)


def verify_outputs(world: Path, profile: Path) -> None:
    """Load both files the way the apps do; a file that does not load is not left unflagged."""
    import yaml

    from kpservo.batch.ablation.config import load_profile
    from kpservo.pipeline.appconfig import WorldConf

    WorldConf(**yaml.safe_load(world.read_text())).build()
    load_profile(str(profile))


def rel(path: Path) -> str:
    """A path relative to the repository when inside it (results files stay portable)."""
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def table(cal, truth: dict | None) -> str:
    rows = [("sigma_d_px", cal.sigma_d_px), ("static_fraction", cal.static_fraction),
            ("corr_px", cal.corr_px), ("corr_static_px", cal.corr_static_px),
            ("corr_jitter_px", cal.corr_jitter_px), ("hole_rate", cal.hole_rate)]  # fmt: skip
    if cal.scale_bias is not None:
        rows.append(("scale_bias", cal.scale_bias))
    head = f"{'quantity':18s} {'fitted':>10s} {'± se':>9s}"
    if truth:
        head += f" {'true':>8s} {'error':>8s}"
    out = [head]
    for k, v in rows:
        if not math.isfinite(v):
            out.append(f"{k:18s} {'n/a':>10s}  (not measurable here)")
            continue
        line = f"{k:18s} {v:10.4g} {cal.se.get(k, float('nan')):9.2g}"
        if truth:
            t = truth.get(k.replace("_static", "").replace("_jitter", ""))
            line += f" {t:8.4g} {100 * (v - t) / t:+7.1f}%" if t else ""
        out.append(line)
    return "\n".join(out)


def main(argv=None) -> int:
    try:
        args = parse_args(argv)
        command = "python scripts/calibrate_depth.py " + " ".join(
            shlex.quote(x) for x in (sys.argv[1:] if argv is None else argv)
        )
        with Progress(enabled=not args.no_progress) as progress:
            depths, intr, desc, quantum, truth = capture(args, progress)
            cfg = depthcal.DepthCalConfig(
                baseline_m=args.baseline_m, remove_frame_planes=args.allow_drift,
                max_corr_ratio=args.max_corr_ratio, seed=args.seed,
            )  # fmt: skip
            cal = depthcal.fit_depth_noise(
                depths, intr, cfg, plane_distance_m=args.plane_distance_m,
                depth_quantum_m=quantum, progress=progress,
            )  # fmt: skip
    except (CliError, depthcal.DepthCalError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    world = args.out_dir / "world" / f"{args.name}.yaml"
    profile = args.out_dir / "profile" / f"{args.name}_depth.yaml"
    write_yaml(world, header(cal, args, desc, command, f"World '{args.name}': this camera's "
               "stereo depth noise on the T-shape") + ["# Fields: WorldConf "
               "(kpservo/pipeline/appconfig.py)."], world_fields(cal))  # fmt: skip
    write_yaml(profile, header(cal, args, desc, command, "Tracker-profile depth section of "
               f"'{args.name}' (the TrackerProfile stereo fields)") + [
               "# Fields: kpservo.sim.observe.TrackerProfile; merge into a conf/profile/<tracker>"
               ".yaml (whose depth_sigma_rel then holds only what the tracker adds)."],
               profile_fields(cal))  # fmt: skip
    verify_outputs(world, profile)
    out_json = args.json or ROOT / "results" / f"depthcal_{args.name}.json"
    out_json.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "command": command,
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "host": platform.node(),
        "source": desc,
        "depth_quantum_m": quantum,
        "plane_distance_m": args.plane_distance_m,
        "calibration": cal.to_dict(),
        "truth": truth,
        "world_yaml": rel(world),
        "profile_yaml": rel(profile),
        "world": world_fields(cal),
        "profile": profile_fields(cal),
    }
    out_json.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    print(table(cal, truth))
    print(f"wrote {rel(world)}\n      {rel(profile)}\n      {rel(out_json)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
