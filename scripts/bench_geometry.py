"""Benchmark of kpservo.geometry: accuracy, latency, batched throughput, solvers, refinement.

    python scripts/bench_geometry.py            # full run  -> results/bench_geometry.json
    python scripts/bench_geometry.py --quick    # smoke run (small sizes, few repeats)

Sections (each figure beside its baseline, measured in the same run):
  accuracy   ransac_kabsch vs oracle-inlier Kabsch vs Open3D RANSAC (N=300, 30 % outliers, 2 mm)
  latency    one jitted problem (N=300, H=128) vs Open3D, per problem
  batched    B=4096 × N=256 × H=128 in one vmapped call vs a per-problem loop, with the floor
  solvers    Kabsch rotation solvers (horn_power / horn / svd), batched, time and accuracy
  scoring    hypothesis scoring as the 16-feature product vs materialising (H, N, 3)
  refine     ray-aware Gauss–Newton vs plain KU on a tilted plane
Open3D rows are skipped with a note when open3d is not importable (pip install open3d==0.20.0).
Runs on CPU and, unchanged, on a CUDA GPU if JAX sees one.
"""

from __future__ import annotations

import argparse
import functools
import json
import platform
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation as SciRot

from kpservo.geometry import kabsch_umeyama, ransac_kabsch
from kpservo.geometry.kabsch import METHODS
from kpservo.geometry.ransac import residual_coefficients, residual_features
from kpservo.geometry.refine import RayNoise, refine_pose_ray_aware
from kpservo.timing import median_time

try:
    import open3d as o3d
except ImportError:  # pragma: no cover - optional baseline
    o3d = None

REPO = Path(__file__).resolve().parents[1]
NOISE_M = 0.002
THRESHOLD_M = 0.01  # ≈ 3.5 σ of ‖n_q − R n_p‖ for 2 mm per axis on both sides
# Peak rates for the floor estimate (fp32 non-tensor-core FLOP/s, HBM bytes/s).
PEAKS = {"H100": (67e12, 3.35e12), "H200": (67e12, 4.8e12), "A100": (19.5e12, 2.0e12)}


def _block(x):
    return jax.tree_util.tree_map(lambda a: a.block_until_ready(), x)


def timeit(fn, repeats: int, warmup: int = 2) -> float:
    """Median wall time of fn() in seconds after warm-up (fn must block)."""
    return median_time(fn, repeats, warmup)[0]


def rot_err_deg(R_est, R_true) -> np.ndarray:
    """(B, 3, 3) × 2 -> (B,) geodesic angle, degrees, float64."""
    R = np.einsum("bji,bjk->bik", np.asarray(R_est, np.float64), np.asarray(R_true, np.float64))
    return np.degrees(np.linalg.norm(SciRot.from_matrix(R).as_rotvec(), axis=-1))


def make_problems(rng, B, N, outlier_ratio, noise=NOISE_M):
    """Random rigid problems, object ~30 cm at ~1 m; outliers spread over the object's box."""
    P = rng.uniform(-0.15, 0.15, size=(B, N, 3)) + np.array([0.0, 0.0, 1.0])
    R = SciRot.random(B, random_state=rng).as_matrix()
    t = rng.normal(size=(B, 3)) * 0.1
    Q = np.einsum("bij,bnj->bni", R, P) + t[:, None] + noise * rng.normal(size=(B, N, 3))
    out = np.zeros((B, N), bool)
    k = int(round(outlier_ratio * N))
    for b in range(B):
        out[b, rng.permutation(N)[:k]] = True
    fake = rng.uniform(-0.3, 0.3, size=(B, N, 3)) + t[:, None] + np.array([0.0, 0.0, 1.0])
    Q = np.where(out[..., None], fake, Q)
    return P.astype(np.float32), Q.astype(np.float32), R, t, out


def open3d_ransac(P, Q, threshold):
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P.astype(np.float64)))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Q.astype(np.float64)))
    idx = np.arange(len(P), dtype=np.int32)
    corres = o3d.utility.Vector2iVector(np.stack([idx, idx], axis=1))
    reg = o3d.pipelines.registration
    res = reg.registration_ransac_based_on_correspondence(
        src,
        dst,
        corres,
        threshold,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [],
        reg.RANSACConvergenceCriteria(100000, 0.999),  # Open3D's defaults
    )
    T = np.asarray(res.transformation)
    return T[:3, :3], T[:3, 3]


def ransac_fn(H, **kw):
    return functools.partial(ransac_kabsch, num_hypotheses=H, threshold=THRESHOLD_M, **kw)


# ----------------------------------------------------------------------------------------
def bench_accuracy(args, out):
    rng = np.random.default_rng(0)
    B, N, H = (40 if args.quick else 200), 300, 128
    P, Q, R, t, outl = make_problems(rng, B, N, 0.3)
    keys = jax.random.split(jax.random.key(0), B)
    f = jax.jit(jax.vmap(ransac_fn(H)))
    res = _block(f(keys, jnp.asarray(P), jnp.asarray(Q), jnp.ones((B, N), bool)))
    oracle = jax.jit(jax.vmap(kabsch_umeyama))(
        jnp.asarray(P), jnp.asarray(Q), jnp.asarray(~outl, jnp.float32)
    )
    rows = {
        "ransac_kabsch": (res.pose.R, res.pose.t),
        "oracle_kabsch": (oracle.pose.R, oracle.pose.t),
    }
    if o3d is not None:
        Ro, to = zip(*(open3d_ransac(P[b], Q[b], THRESHOLD_M) for b in range(B)))
        rows["open3d_ransac"] = (np.stack(Ro), np.stack(to))
    table = {}
    for name, (Re, te) in rows.items():
        er = rot_err_deg(Re, R)
        et = np.linalg.norm(np.asarray(te, np.float64) - t, axis=1) * 1e3
        table[name] = {
            "rot_err_deg_median": float(np.median(er)),
            "rot_err_deg_p90": float(np.percentile(er, 90)),
            "trans_err_mm_median": float(np.median(et)),
            "trans_err_mm_p90": float(np.percentile(et, 90)),
        }
    ours = table["ransac_kabsch"]["rot_err_deg_median"]
    acc = {"problems": B, "N": N, "outliers": 0.3, "noise_m": NOISE_M, "H": H, "rows": table}
    acc["ok_rate"] = float(np.mean(np.asarray(res.ok)))
    acc["ratio_to_oracle"] = ours / table["oracle_kabsch"]["rot_err_deg_median"]
    if "open3d_ransac" in table:
        acc["ratio_to_open3d"] = ours / table["open3d_ransac"]["rot_err_deg_median"]
    else:
        acc["note"] = "open3d not installed: Open3D rows skipped"
    print(f"\n[accuracy] {B} problems, N={N}, 30 % outliers, 2 mm noise, H={H}")
    print(f"{'method':<16}{'rot med °':>11}{'rot p90 °':>11}{'t med mm':>10}{'t p90 mm':>10}")
    for name, r in table.items():
        print(
            f"{name:<16}{r['rot_err_deg_median']:>11.4f}{r['rot_err_deg_p90']:>11.4f}"
            f"{r['trans_err_mm_median']:>10.3f}{r['trans_err_mm_p90']:>10.3f}"
        )
    print(f"ours / oracle = {acc['ratio_to_oracle']:.3f} (accept ≤ 1.1)", end="")
    if "ratio_to_open3d" in acc:
        print(f";  ours / Open3D = {acc['ratio_to_open3d']:.3f} (accept ≤ 0.333)")
    else:
        print(f";  {acc['note']}")
    out["accuracy"] = acc


def bench_latency(args, out):
    rng = np.random.default_rng(1)
    N, H = 300, 128
    P, Q, *_ = make_problems(rng, 1, N, 0.3)
    P, Q = P[0], Q[0]
    f = jax.jit(ransac_fn(H))
    Pj, Qj, v, key = jnp.asarray(P), jnp.asarray(Q), jnp.ones(N, bool), jax.random.key(0)
    reps = 20 if args.quick else 200
    t_ours = timeit(lambda: _block(f(key, Pj, Qj, v)), reps, warmup=3)
    lat = {"N": N, "H": H, "ours_s": t_ours}
    line = f"\n[latency] one problem N={N}, H={H}: ours {t_ours * 1e3:.3f} ms"
    if o3d is not None:
        t_o3d = timeit(lambda: open3d_ransac(P, Q, THRESHOLD_M), reps, warmup=3)
        lat["open3d_s"] = t_o3d
        lat["ratio_ours_to_open3d"] = t_ours / t_o3d
        line += f", Open3D {t_o3d * 1e3:.3f} ms, ratio {t_ours / t_o3d:.3f} (accept ≤ 1)"
    else:
        lat["note"] = "open3d not installed: Open3D row skipped"
        line += f"; {lat['note']}"
    print(line)
    out["latency"] = lat


def _peaks(device):
    kind = getattr(device, "device_kind", "") or ""
    for name, peaks in PEAKS.items():
        if name in kind:
            return name, peaks
    return None, None


def bench_batched(args, out):
    rng = np.random.default_rng(2)
    B, N, H = (256 if args.quick else 4096), 256, 128
    P, Q, *_ = make_problems(rng, B, N, 0.3)
    valid = rng.uniform(size=(B, N)) > 0.05
    Pj, Qj, vj = jnp.asarray(P), jnp.asarray(Q), jnp.asarray(valid)
    keys = jax.random.split(jax.random.key(0), B)
    fb = jax.jit(jax.vmap(ransac_fn(H)))
    reps = 3 if args.quick else 10
    t_batch = timeit(lambda: _block(fb(keys, Pj, Qj, vj)), reps, warmup=2)
    # Per-problem loop of the same jitted single-problem kernel, on a sample, extrapolated.
    f1 = jax.jit(ransac_fn(H))
    loop_n = min(B, 16 if args.quick else 128)

    def loop():
        for b in range(loop_n):
            _block(f1(keys[b], Pj[b], Qj[b], vj[b]))

    t_loop = timeit(loop, 3 if args.quick else 5, warmup=1) * (B / loop_n)
    # Floor: the (H, 16)·(16, N) product per problem, plus reading P, Q, valid once.
    flops = 2.0 * 16 * B * H * N
    bytes_in = B * N * (3 + 3 + 1) * 4.0
    bytes_scores = 2 * B * H * N * 4.0  # (B, H, N) float32 written and read once by XLA
    dev = jax.devices()[0]
    name, peaks = _peaks(dev)
    bat = {
        "B": B,
        "N": N,
        "H": H,
        "batched_s": t_batch,
        "loop_s_extrapolated": t_loop,
        "loop_sample": loop_n,
        "speedup": t_loop / t_batch,
        "flops": flops,
        "bytes_min": bytes_in,
        "bytes_with_scores": bytes_in + bytes_scores,
    }
    print(f"\n[batched] B={B} × N={N} × H={H} on {dev.platform} ({dev.device_kind})")
    print(f"batched (one vmapped call): {t_batch * 1e3:.2f} ms")
    print(
        f"per-problem loop: {t_loop * 1e3:.1f} ms (measured on {loop_n} problems, × {B / loop_n:g}"
        f" extrapolated), speed-up {t_loop / t_batch:.1f}×"
    )
    if peaks is not None:
        fl, bw = peaks
        floor_min = max(flops / fl, bytes_in / bw)
        floor_scores = max(flops / fl, (bytes_in + bytes_scores) / bw)
        bat.update(
            device_peaks={"name": name, "flops_per_s": fl, "bytes_per_s": bw},
            floor_s_min=floor_min,
            floor_s_with_scores=floor_scores,
        )
        print(
            f"floor ({name}: {fl / 1e12:.0f} TFLOP/s fp32, {bw / 1e12:.2f} TB/s): "
            f"{flops / 1e9:.2f} GFLOP, {bytes_in / 1e6:.0f} MB in -> {floor_min * 1e3:.3f} ms; "
            f"with (B,H,N) scores through memory {floor_scores * 1e3:.3f} ms"
        )
    else:
        bat["floor_note"] = f"no peak rates known for {dev.device_kind!r}; floor not estimated"
        print(f"floor: {flops / 1e9:.2f} GFLOP, {bytes_in / 1e6:.0f} MB in; {bat['floor_note']}")
    out["batched"] = bat


def bench_solvers(args, out):
    rng = np.random.default_rng(3)
    B, N = (512 if args.quick else 4096), 64
    P, Q, R, *_ = make_problems(rng, B, N, 0.0)
    w = rng.uniform(0.0, 1.0, size=(B, N)).astype(np.float32)
    Pj, Qj, wj = jnp.asarray(P), jnp.asarray(Q), jnp.asarray(w)
    # float64 SVD reference on the same weighted problems.
    wn = w / w.sum(1, keepdims=True)
    Pc = P - np.einsum("bn,bni->bi", wn, P)[:, None]
    Qc = Q - np.einsum("bn,bni->bi", wn, Q)[:, None]
    Hm = np.einsum("bn,bni,bnj->bij", wn, Qc.astype(np.float64), Pc.astype(np.float64))
    U, _, Vt = np.linalg.svd(Hm)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.broadcast_to(np.eye(3), (B, 3, 3)).copy()
    D[:, 2, 2] = d
    R_ref = U @ D @ Vt
    rows = {}
    reps = 5 if args.quick else 20
    print(f"\n[solvers] batched weighted Kabsch, B={B} × N={N}")
    for m in METHODS:
        f = jax.jit(jax.vmap(functools.partial(kabsch_umeyama, method=m)))
        res = _block(f(Pj, Qj, wj))
        t = timeit(lambda f=f: _block(f(Pj, Qj, wj)), reps)
        err = rot_err_deg(res.pose.R, R_ref)
        g = jax.jit(jax.grad(lambda Q, m=m: jnp.sum(kabsch_umeyama(Pj[0], Q, method=m).pose.R)))
        grad_finite_at_identity = bool(np.all(np.isfinite(np.asarray(g(Pj[0])))))
        rows[m] = {
            "time_s": t,
            "err_vs_float64_deg_max": float(err.max()),
            "err_vs_float64_deg_median": float(np.median(err)),
            "grad_finite_at_identity": grad_finite_at_identity,
        }
        print(
            f"{m:<12}{t * 1e3:>9.2f} ms  err vs float64: median {np.median(err):.2e}° "
            f"max {err.max():.2e}°  grad at identity finite: {grad_finite_at_identity}"
        )
    base = rows["svd"]["time_s"]
    for m in rows:
        rows[m]["speedup_vs_svd"] = base / rows[m]["time_s"]
    out["solvers"] = {"B": B, "N": N, "rows": rows}


def bench_scoring(args, out):
    rng = np.random.default_rng(4)
    B, N, H = (256 if args.quick else 1024), 256, 128
    P = jnp.asarray(rng.normal(size=(B, N, 3)), jnp.float32)
    Q = jnp.asarray(rng.normal(size=(B, N, 3)), jnp.float32)
    R = jnp.asarray(SciRot.random(B * H, random_state=rng).as_matrix().reshape(B, H, 3, 3))
    R = R.astype(jnp.float32)
    t = jnp.asarray(rng.normal(size=(B, H, 3)), jnp.float32)
    tau2 = 0.01

    def features(P, Q, R, t):
        feats, base = residual_features(P, Q)
        coefs = jax.vmap(residual_coefficients)(R, t)
        r2 = base[None] + jnp.einsum("hf,nf->hn", coefs, feats, precision="highest")
        return jnp.sum(jnp.minimum(r2, tau2), axis=1)

    def materialised(P, Q, R, t):
        d = jnp.einsum("hij,nj->hni", R, P, precision="highest") + t[:, None] - Q[None]
        return jnp.sum(jnp.minimum(jnp.sum(d * d, -1), tau2), axis=1)

    fa, fb = jax.jit(jax.vmap(features)), jax.jit(jax.vmap(materialised))
    a, b = fa(P, Q, R, t), fb(P, Q, R, t)
    reps = 3 if args.quick else 10
    ta = timeit(lambda: _block(fa(P, Q, R, t)), reps)
    tb = timeit(lambda: _block(fb(P, Q, R, t)), reps)
    diff = float(jnp.max(jnp.abs(a - b)) / tau2)
    print(
        f"\n[scoring] B={B} × H={H} × N={N}: 16-feature product {ta * 1e3:.2f} ms, "
        f"materialised (B,H,N,3) {tb * 1e3:.2f} ms, ratio {tb / ta:.2f}×; "
        f"max |Δ MSAC| / τ² = {diff:.1e}"
    )
    out["scoring"] = {
        "B": B,
        "N": N,
        "H": H,
        "features_s": ta,
        "materialised_s": tb,
        "speedup": tb / ta,
        "max_abs_diff_over_tau2": diff,
    }


def _tilted_plane_frames(rng, B, N, tilt_deg, depth_rel, pixel_sigma, f, half):
    """Two RGB-D views (reference and current) of N points on a plane tilted tilt_deg at 1 m.

    The body rotates about the plane normal (±20°) and shifts ±2 cm between the views; both
    views get pixel noise (σ px) and multiplicative depth noise (σ = depth_rel · z).
    Returns P, Q (B, N, 3), R_true (B, 3, 3), normal in the current frame (B, 3).
    """
    tilt = SciRot.from_euler("x", tilt_deg, degrees=True)
    normal0, u, v = tilt.apply([0.0, 0.0, -1.0]), tilt.apply([1.0, 0.0, 0.0]), None
    v = np.cross(normal0, u)
    ab = rng.uniform(-half, half, size=(B, N, 2))
    X0 = np.array([0.0, 0.0, 1.0]) + ab[..., :1] * u + ab[..., 1:] * v
    ang = np.radians(rng.uniform(-20, 20, size=B))
    R = SciRot.from_rotvec(ang[:, None] * normal0).as_matrix()
    c = X0.mean(1, keepdims=True)
    X1 = np.einsum("bij,bnj->bni", R, X0 - c) + c + rng.normal(size=(B, 1, 3)) * 0.02

    def observe(X):
        uv = X[..., :2] / X[..., 2:] * f + pixel_sigma * rng.normal(size=X[..., :2].shape)
        z = X[..., 2] * (1.0 + depth_rel * rng.normal(size=X[..., 2].shape))
        return np.concatenate([uv / f * z[..., None], z[..., None]], axis=-1)

    normal1 = np.einsum("bij,j->bi", R, normal0)
    return observe(X0).astype(np.float32), observe(X1).astype(np.float32), R, normal1


def bench_refine(args, out):
    rng = np.random.default_rng(5)
    B, N = (100 if args.quick else 1000), 150
    f, px, depth_rel = 600.0, 0.3, 0.02
    rows = {}
    print(f"\n[refine] rotation error about the plane normal, {B} frame pairs, N={N}, 0.3 px")
    for tilt, dr, half in [(30.0, depth_rel, 0.1), (0.0, depth_rel, 0.1), (30.0, 0.0, 0.1)]:
        P, Q, R, n1 = _tilted_plane_frames(rng, B, N, tilt, dr, px, f, half)
        noise = RayNoise(depth_rel=max(dr, 1e-4), pixel_sigma=px, focal_px=f)
        ku = jax.jit(jax.vmap(lambda P, Q: kabsch_umeyama(P, Q).pose))(P, Q)
        gn = jax.jit(
            jax.vmap(
                lambda P, Q, p0, noise: refine_pose_ray_aware(
                    P, Q, jnp.ones(P.shape[0], bool), p0, noise
                ),
                in_axes=(0, 0, 0, None),
            )
        )(P, Q, ku, noise)
        key = f"tilt{tilt:g}_depth{dr * 100:g}pct"
        rows[key] = {}
        for name, pose in (("ku", ku), ("ray_gn", gn)):
            dR = np.einsum("bij,bkj->bik", np.asarray(pose.R, np.float64), R)
            rv = SciRot.from_matrix(dR).as_rotvec()
            about_n = np.abs(np.degrees(np.einsum("bi,bi->b", rv, n1)))
            total = np.degrees(np.linalg.norm(rv, axis=1))
            rows[key][name] = {
                "about_normal_deg_median": float(np.median(about_n)),
                "about_normal_deg_p90": float(np.percentile(about_n, 90)),
                "total_deg_median": float(np.median(total)),
            }
            print(
                f"{key:<22}{name:<8} about normal {np.median(about_n):.3f}° median / "
                f"{np.percentile(about_n, 90):.3f}° p90; total {np.median(total):.3f}° median"
            )
    out["refine"] = {"B": B, "N": N, "pixel_sigma": px, "focal_px": f, "rows": rows}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes, few repeats (smoke run)")
    ap.add_argument(
        "--sections",
        default="accuracy,latency,batched,solvers,scoring,refine",
        help="comma-separated subset",
    )
    ap.add_argument("--out", default=str(REPO / "results" / "bench_geometry.json"))
    args = ap.parse_args()
    out = {
        "machine": {
            "processor": platform.processor(),
            "platform": platform.platform(),
            "jax": jax.__version__,
            "devices": [str(d) for d in jax.devices()],
            "device_kind": jax.devices()[0].device_kind,
            "open3d": getattr(o3d, "__version__", None),
        },
        "quick": args.quick,
    }
    sections = {
        "accuracy": bench_accuracy,
        "latency": bench_latency,
        "batched": bench_batched,
        "solvers": bench_solvers,
        "scoring": bench_scoring,
        "refine": bench_refine,
    }
    for name in args.sections.split(","):
        sections[name.strip()](args, out)
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
