"""Figures for identification, the input map and the PD loop on synthetic poses.

    python scripts/report_identify.py [--worlds 1000] [--seeds 20] [--out PATH.json]

Prints a table and writes JSON with:
  dims: fraction of sequences whose discovered (d_t, d_r) is right, per scenario, with 1 mm /
        0.1° pose noise (about the keypoint centroid);
  input_map: relative Frobenius error ‖M̂ − M‖/‖M‖ on the planar (2, 1) mechanism vs the
        analytic map of eq. (1) in the discovered axes (pivot compensation with and without the
        commands, raw KU translation), noise-free and noisy;
  coupling (planar case, with and without pivot compensation):
        leak_m_per_rad — RMS ‖q_t‖ / RMS |q_r| over a pure-rotation sequence (translation
            the configuration reports per radian of turning; 0 is ideal);
        M_block_m_per_rad — ‖M_tr‖_F / ‖M_rr‖_F of the fitted map (translation speed per
            rotation speed);
        fit_relative_residual — how far q̇ = M u is from constant;
  closed_loop: success rate of the PD loop (kp = 0.2, kd = 0.3) on a pose-level JAX plant of
        the planar mechanism from random starts to random goals, each world identified from
        its own 120-step excitation; success = converged (done) within 300 steps with the true
        error at that step under 2× the tolerances.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

REPO = Path(__file__).resolve().parents[1]

from kpservo.control import make_pd_controller, pd_init, pd_step  # noqa: E402
from kpservo.geometry import so3  # noqa: E402
from kpservo.identify import (  # noqa: E402
    analytic_input_map,
    discover_config_space,
    fit_input_map_masked,
    fit_input_map_report,
)
from kpservo.identify import synthetic as synth  # noqa: E402

NOISE_T, NOISE_R = 1e-3, float(np.deg2rad(0.1))
DT, T_EX, STEPS = 0.1, 120, 300
TOL_T, TOL_R = 5e-3, float(np.deg2rad(1.0))


def f32(x):
    return jnp.asarray(x, jnp.float32)


def rel_err(A, B):
    return float(np.linalg.norm(np.asarray(A) - np.asarray(B)) / np.linalg.norm(np.asarray(B)))


def planar_truth(cs, seq, n):
    x = seq.A_t[:, 0] - np.dot(seq.A_t[:, 0], n) * n
    x /= np.linalg.norm(x)
    R_QF = np.stack([x, np.cross(n, x), n], axis=1)
    U_t, U_r = cs.concrete()
    return analytic_input_map(
        U_t,
        U_r,
        f32(R_QF),
        jnp.zeros(3),
        lift_t=f32(R_QF.T @ seq.A_t),
        lift_r=f32(R_QF.T @ seq.A_r),
    )


def dims_figures(seeds: int) -> dict:
    cases = {
        "planar_2_1": (lambda r: synth.planar(r, **NOISE)[0], (2, 1)),
        "line_1_0": (lambda r: synth.straight_line(r, **NOISE), (1, 0)),
        "turn_in_place_0_1": (lambda r: synth.turn_in_place(r, **NOISE), (0, 1)),
        "gantry_3_0": (lambda r: synth.gantry(r, **NOISE), (3, 0)),
        "six_dof_3_3": (lambda r: synth.six_dof(r, **NOISE), (3, 3)),
        "still_0_0": (lambda r: synth.still(r, T=T_EX, **NOISE), (0, 0)),
    }
    out = {}
    for name, (make, want) in cases.items():
        for mode in ("pivot", "raw"):
            hits = 0
            for s in range(seeds):
                seq = make(np.random.default_rng(1000 + s))
                cs = discover_config_space(
                    f32(seq.R),
                    f32(seq.t),
                    ref_centroid=f32(seq.centroid),
                    translation_origin=mode,
                )
                hits += (cs.d_t, cs.d_r) == want
            out[f"{name}/{mode}"] = hits / seeds
    return out


NOISE = dict(noise_t=NOISE_T, noise_r=NOISE_R)


def input_map_and_coupling(seeds: int) -> tuple[dict, dict]:
    errs = {}
    coupling = {
        k: {"leak_m_per_rad": [], "M_block_m_per_rad": [], "fit_relative_residual": []}
        for k in ("pivot", "raw")
    }
    for noisy in (False, True):
        for mode in ("pivot+inputs", "pivot", "raw"):
            errs[f"{mode}/{'noisy' if noisy else 'noise_free'}"] = []
        for s in range(seeds):
            rng = np.random.default_rng(2000 + s)
            seq, n = synth.planar(rng, **(NOISE if noisy else {}))
            R, t, u = f32(seq.R), f32(seq.t), f32(seq.u)
            for mode in ("pivot+inputs", "pivot", "raw"):
                kw = {"ref_centroid": f32(seq.centroid)}
                if mode == "pivot+inputs":
                    kw["inputs"] = u
                if mode == "raw":
                    kw = {"translation_origin": "raw"}
                cs = discover_config_space(R, t, **kw)
                if (cs.d_t, cs.d_r) != (2, 1):
                    errs[f"{mode}/{'noisy' if noisy else 'noise_free'}"].append(np.inf)
                    continue
                fit = fit_input_map_report(cs.trim(cs.to_configs(R, t)), u, seq.dt)
                e = rel_err(fit.M, planar_truth(cs, seq, n))
                errs[f"{mode}/{'noisy' if noisy else 'noise_free'}"].append(e)
                if noisy or mode == "pivot+inputs":
                    continue
                # coupling on this world: a pure turn about the pivot, ±30°
                u_rot = np.zeros_like(seq.u)
                u_rot[:, 2] = np.sin(np.linspace(0, 4 * np.pi, len(u_rot))) * 2.0
                rot = synth.simulate(
                    np.random.default_rng(s), seq.A_t, seq.A_r, c0=seq.c0, u=u_rot, T=len(u_rot)
                )
                q = np.asarray(cs.to_configs(f32(rot.R), f32(rot.t)))
                leak = np.sqrt(np.mean(np.sum(q[:, :3] ** 2, 1))) / np.sqrt(np.mean(q[:, 3] ** 2))
                M = np.asarray(fit.M)
                c = coupling[mode]
                c["leak_m_per_rad"].append(leak)
                c["M_block_m_per_rad"].append(np.linalg.norm(M[:2, 2:]) / np.linalg.norm(M[2:, 2:]))
                c["fit_relative_residual"].append(float(fit.relative_residual))
    summ = lambda v: {"median": float(np.median(v)), "max": float(np.max(v))}  # noqa: E731
    return (
        {k: summ(v) for k, v in errs.items()},
        {m: {k: summ(v) for k, v in d.items()} for m, d in coupling.items()},
    )


# ---- pose-level closed loop (JAX) ----------------------------------------------------


def _world(key):
    """Random planar mechanism: normal n, in-plane actuator mix A_t (3, 2), A_r (3,), pivot."""
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    n = jax.random.normal(k1, (3,))
    n = n / jnp.linalg.norm(n)
    a = jnp.where(jnp.abs(n[0]) < 0.9, jnp.array([1.0, 0, 0]), jnp.array([0, 1.0, 0]))
    e1 = jnp.cross(n, a)
    e1 = e1 / jnp.linalg.norm(e1)
    E = jnp.stack([e1, jnp.cross(n, e1)], 1)
    mix = jax.random.normal(k2, (2, 2)) * 0.3 + jnp.eye(2)
    A_t = 0.1 * E @ mix
    A_r = 0.5 * n
    c0 = jnp.array([0.25, -0.15, 1.0]) + 0.05 * jax.random.normal(k3, (3,))
    off = jax.random.normal(k4, (3,))
    centroid = c0 + 0.03 * off / jnp.linalg.norm(off)
    return A_t, A_r, c0, centroid, k5


def _pose(R, c, c0):
    return R, c - R @ c0


def _noisy(key, R, t, centroid):
    k1, k2 = jax.random.split(key)
    Rn = so3.exp(jax.random.normal(k1, (3,)) * NOISE_R)
    b = R @ centroid + t
    return Rn @ R, Rn @ (t - b) + b + jax.random.normal(k2, (3,)) * NOISE_T


def _mech_step(R, c, u3, A_t, A_r):
    return so3.exp(DT * A_r * u3[2]) @ R, c + DT * A_t @ u3[:2]


def closed_loop_world(key, mode: str):
    A_t, A_r, c0, centroid, key = _world(key)
    kx, kn, ks, kg, kl = jax.random.split(key, 5)
    # identification: 120 random steps, poses with 1 mm / 0.1° noise
    u_ex = jax.random.normal(kx, (T_EX, 3))

    def ex(carry, u3):
        R, c = carry
        R, c = _mech_step(R, c, u3, A_t, A_r)
        return (R, c), _pose(R, c, c0)

    R0, cz = jnp.eye(3), c0
    _, (Rs, ts) = jax.lax.scan(ex, (R0, cz), u_ex)
    Rs = jnp.concatenate([R0[None], Rs])
    ts = jnp.concatenate([jnp.zeros((1, 3)), ts])
    Rs, ts = jax.vmap(_noisy, (0, 0, 0, None))(jax.random.split(kn, T_EX + 1), Rs, ts, centroid)
    if mode == "raw":
        cs = discover_config_space(Rs, ts, translation_origin="raw")
    else:
        cs = discover_config_space(Rs, ts, ref_centroid=centroid)
    right_dims = (jnp.sum(cs.mask_t) == 2) & (jnp.sum(cs.mask_r) == 1)
    q_ex = cs.to_configs(Rs, ts)
    u6 = jnp.zeros((T_EX, 6)).at[:, jnp.array([0, 1, 3])].set(u_ex)
    fit = fit_input_map_masked(q_ex, u6, cs.mask, DT)
    params = make_pd_controller(fit.M, DT, mask=cs.mask, tol_t=TOL_T, tol_r=TOL_R)

    # start and goal: joint states within ±20 cm and ±60°
    def joint_pose(k):
        k1, k2 = jax.random.split(k)
        s = jax.random.uniform(k1, (2,), minval=-2.0, maxval=2.0)  # × A_t columns (0.1 m)
        th = jax.random.uniform(k2, (), minval=-1.0, maxval=1.0) * np.deg2rad(60)
        R = so3.exp(th * A_r / jnp.linalg.norm(A_r))
        return R, c0 + A_t @ s

    Rg, cg = joint_pose(kg)
    Rst, cst = joint_pose(ks)
    q_goal = cs.to_config(*_pose(Rg, cg, c0))

    def step(carry, k):
        R, c, st = carry
        q = cs.to_config(*_noisy(k, *_pose(R, c, c0), centroid))
        u, st, info = pd_step(params, st, q, q_goal)
        u3 = u[jnp.array([0, 1, 3])]
        # true error (plant coordinates): pivot position and turning angle
        err_c = jnp.linalg.norm(c - cg)
        err_th = so3.geodesic_distance(R, Rg)
        R, c = _mech_step(R, c, u3, A_t, A_r)
        return (R, c, st), (info.done, err_c, err_th)

    _, (done, err_c, err_th) = jax.lax.scan(
        step, (Rst, cst, pd_init(params)), jax.random.split(kl, STEPS)
    )
    first = jnp.argmax(done)
    ok = right_dims & fit.ok & done[-1] & (err_c[first] < 2 * TOL_T) & (err_th[first] < 2 * TOL_R)
    return ok, done[-1], first, right_dims, cs.rms_t[1]


def closed_loop_figures(worlds: int) -> dict:
    out = {}
    keys = jax.random.split(jax.random.PRNGKey(0), worlds)
    for mode in ("pivot", "raw"):
        run = jax.jit(jax.vmap(lambda k, mode=mode: closed_loop_world(k, mode)))
        ok, done, first, dims, rms2 = jax.block_until_ready(run(keys))
        ok, done, first = np.asarray(ok), np.asarray(done), np.asarray(first)
        dims, rms2 = np.asarray(dims), np.asarray(rms2)
        out[mode] = {
            "worlds": worlds,
            "success_rate": float(ok.mean()),
            "success_rate_given_right_dims": float(ok[dims].mean()) if dims.any() else None,
            "done_rate": float(done.mean()),
            "right_dims_rate": float(dims.mean()),
            # why dims were wrong: the excitation's 2nd translation direction stayed small
            "wrong_dims_max_rms_t2_m": float(rms2[~dims].max()) if (~dims).any() else None,
            "median_steps_to_done": float(np.median(first[done])) if done.any() else None,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", type=int, default=1000)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--out", type=Path, default=REPO / "results" / "identify_report.json")
    args = ap.parse_args()
    t0 = time.time()
    dims = dims_figures(args.seeds)
    m_err, coupling = input_map_and_coupling(args.seeds)
    loop = closed_loop_figures(args.worlds)
    report = {
        "dims_correct_rate": dims,
        "input_map_relative_error": m_err,
        "coupling_planar": coupling,
        "closed_loop": loop,
        "settings": {
            "noise_t_m": NOISE_T,
            "noise_r_rad": NOISE_R,
            "dt_s": DT,
            "excitation_steps": T_EX,
            "loop_steps": STEPS,
            "tol_t_m": TOL_T,
            "tol_r_rad": TOL_R,
            "seeds": args.seeds,
        },
        "machine": {"processor": platform.processor(), "devices": [str(d) for d in jax.devices()]},
        "seconds": round(time.time() - t0, 1),
    }
    print("discovered dims correct (1 mm / 0.1° noise):")
    for k, v in dims.items():
        print(f"  {k:28s} {v:6.2f}")
    print("input map, relative Frobenius error vs eq. (1) (planar 2+1):")
    for k, v in m_err.items():
        print(f"  {k:28s} median {v['median']:.4f}  max {v['max']:.4f}")
    print("rotation→translation coupling, planar, noise-free (median):")
    for m, d in coupling.items():
        print(
            f"  {m:6s} leak {d['leak_m_per_rad']['median']:.4f} m/rad   "
            f"M block {d['M_block_m_per_rad']['median']:.4f} m/rad   "
            f"fit residual {d['fit_relative_residual']['median']:.4f}"
        )
    print("closed loop (pose-level planar plant, identified per world):")
    for m, d in loop.items():
        print(
            f"  {m:6s} success {d['success_rate']:.3f} "
            f"(given right dims {d['success_rate_given_right_dims']:.3f})  "
            f"done {d['done_rate']:.3f}  dims {d['right_dims_rate']:.3f}  "
            f"median steps {d['median_steps_to_done']}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
