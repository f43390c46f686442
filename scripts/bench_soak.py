"""Soak: tens of thousands of control steps in the RVR+ twin with faults injected at random.

    python scripts/bench_soak.py [--steps 20000] [--rate 0.01] [--actuator-rate 0.0005]
                                 [--seed 0] [--out results/bench_soak.json]

The twin is identified once (the paper's two sequences), then ``PlanarServo`` drives it to one
random planar goal after another (turn–drive–turn, goals within ±0.12 m of I_0, any heading)
while a ``FaultInjector`` strikes at random: every recoverable fault of the fault table
(dropped, frozen and late frames, depth storms, an occluder, a garbage tracker; lengths 1–6
frames) at ``--rate`` per step, and actuator failures (raise / time out) at
``--actuator-rate``, which abort the episode; the next one starts where the robot stopped. An
episode that ends "lost" (the robot left the view) is followed by a reset of the twin to I_0,
counted as an operator intervention.

Measured (all in this run):
  * resident memory (RSS) every ``--rss-every`` steps; the bound: growth from the end of the
    warm-up (``--warmup`` steps) to the end ≤ ``--rss-bound-mib``, and the least-squares slope
    over the second half, MiB per 1000 steps;
  * step latency = the loop's own compute per step (wall time between two ``apply`` calls
    minus the time inside the twin's render): median / p90 / p99 per window of
    ``--window`` steps. Baseline = the first window after warm-up; the ratio is last / first.
    Also fault-free steps vs steps with a fault active (re-acquisition makes those dearer).
  * every command audited (finite, within the limits): violations must be 0.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]

import numpy as np  # noqa: E402
import psutil  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from kpservo.pipeline.faults import (  # noqa: E402
    RECOVERABLE,
    CommandMonitor,
    Fault,
    FaultInjector,
    body_box_from_world,
    random_faults,
)
from kpservo.pipeline.identification import record_excitation  # noqa: E402
from kpservo.pipeline.rvr import (  # noqa: E402
    ExcitationConfig,
    PlanarServo,
    PlanarServoConfig,
    identify_rvr,
)
from kpservo.sim.rvr import RVRTwin, RVRTwinConfig  # noqa: E402

T_START = np.array([-0.24, 0.02, math.radians(5.0)])
R_START = np.array([0.06, -0.03, math.radians(40.0)])


class _Timed:
    """The twin as source and actuator, timing its own render and counting steps."""

    def __init__(self, twin: RVRTwin, bar, total: int) -> None:
        self.twin, self.bar, self.total = twin, bar, total
        self.apply_t: list[float] = []
        self.render_t: list[float] = []  # start of every render
        self.render_s: list[float] = []  # its duration
        self.num_inputs = 2

    @property
    def intrinsics(self):
        return self.twin.intrinsics

    @property
    def time(self) -> float:
        return self.twin.time

    def project_points(self, pts):
        return self.twin.project_points(pts)

    def capture(self):
        t = time.perf_counter()
        f = self.twin.capture()
        self.render_t.append(t)
        self.render_s.append(time.perf_counter() - t)
        return f

    def apply(self, u, dt):
        self.apply_t.append(time.perf_counter())
        self.bar.update(1)
        if len(self.apply_t) > self.total:
            raise _Done
        self.twin.apply(u, dt)

    def stop(self):
        self.twin.stop()

    def close(self):
        pass


class _Done(BaseException):
    """The step budget is spent: raised from inside ``apply`` to end the last episode (a
    BaseException, so the loop does not take it for an actuator failure)."""


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--rate", type=float, default=0.01, help="recoverable faults per step")
    p.add_argument("--actuator-rate", type=float, default=0.0005, help="actuator faults/step")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--window", type=int, default=2000)
    p.add_argument("--rss-every", type=int, default=250)
    p.add_argument("--rss-bound-mib", type=float, default=64.0)
    p.add_argument("--out", type=Path, default=REPO / "results" / "bench_soak.json")
    a = p.parse_args(argv)
    if a.steps < a.warmup + 2 * a.window:
        p.error("--steps must cover the warm-up and at least two windows")
    return a


def schedule(a) -> list[Fault]:
    rng = np.random.default_rng([a.seed, 0x50A])
    frame = random_faults(rng, a.steps + 10_000, rate=a.rate, kinds=RECOVERABLE)
    busy = {i for f in frame for i in range(f.start, f.start + f.length + 1)}
    act = [
        Fault(str(rng.choice(["actuator_raise", "actuator_timeout"])), int(i), 1)
        for i in np.flatnonzero(rng.random(a.steps + 10_000) < a.actuator_rate)
        if i > a.warmup // 2 and int(i) not in busy
    ]
    return frame + act


def plot(path: Path, rss: np.ndarray, compute: np.ndarray, active: np.ndarray, a) -> None:
    """RSS and step compute (rolling median / p99 over 200 steps) against the step count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    ax0.plot(rss[:, 0], rss[:, 1], color="C0")
    ax0.axvline(a.warmup, color="0.6", ls=":", lw=1)
    ax0.set_ylabel("RSS, MiB")
    ax0.set_title(f"soak: {len(compute)} twin steps, random faults")
    w = 200
    n = len(compute) // w * w
    blocks = compute[:n].reshape(-1, w) * 1e3
    x = np.arange(blocks.shape[0]) * w + w / 2
    ax1.plot(x, np.median(blocks, axis=1), label="median", color="C1")
    ax1.plot(x, np.percentile(blocks, 99, axis=1), label="p99", color="C3", lw=0.8)
    hit = np.flatnonzero(active)
    ax1.plot(hit, np.full(hit.size, 0.03), "|", color="0.5", ms=4, label="fault active",
             transform=ax1.get_xaxis_transform())  # fmt: skip
    ax1.set_yscale("log")
    ax1.set_ylabel("step compute, ms (per 200 steps)")
    ax1.set_xlabel("control step")
    ax1.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    a = parse_args(argv)
    proc = psutil.Process()
    twin = RVRTwin(RVRTwinConfig(seed=a.seed))
    idents = {}
    for kind, start in (("translation", T_START), ("rotation", R_START)):
        twin.reset(pose_2d=start)
        u = ExcitationConfig(kind).commands()
        idents[kind] = identify_rvr(record_excitation(twin, twin, u, twin.config.dt_s), u,
                                    twin.config.dt_s)  # fmt: skip
    servo = PlanarServo(idents["translation"], idents["rotation"], PlanarServoConfig())
    twin.reset(pose_2d=T_START)
    faults = schedule(a)
    bar = tqdm(total=a.steps, desc="soak", unit="step", mininterval=2.0)
    timed = _Timed(twin, bar, a.steps)
    inj = FaultInjector(faults, clock=lambda: twin.time, dt=twin.config.dt_s, seed=a.seed,
                        body_box=body_box_from_world(twin, twin.top_plate_corners()))  # fmt: skip
    limits = np.array([servo.cfg.axis.max_linear_m_s, servo.cfg.axis.max_angular_rad_s])
    monitor = CommandMonitor(inj.actuator(timed), limits)
    src = inj.source(timed)
    rng = np.random.default_rng([a.seed, 0x60A1])
    rss: list[tuple[int, float]] = [(0, proc.memory_info().rss / 2**20)]
    outcomes: dict[str, int] = {}
    resets = 0
    t_start = time.perf_counter()
    try:
        while True:
            goal = np.array([*rng.uniform(-0.12, 0.12, 2), rng.uniform(-math.pi, math.pi)])
            res = servo.run(src, monitor, goal, clock=inj.now, tracker_hook=inj.tracker_hook)
            key = res.status.split(":")[0]
            outcomes[key] = outcomes.get(key, 0) + 1
            if key == "lost" or not twin.in_view(margin_px=5):
                twin.reset(pose_2d=T_START)  # the operator puts the robot back
                resets += 1
            n = len(timed.apply_t)
            if n - rss[-1][0] >= a.rss_every:
                rss.append((n, proc.memory_info().rss / 2**20))
    except _Done:
        pass
    finally:
        bar.close()
        twin.close()
    wall = time.perf_counter() - t_start
    rss.append((len(timed.apply_t), proc.memory_info().rss / 2**20))

    # per-step compute: wall time between consecutive applies minus the renders inside it
    t = np.asarray(timed.apply_t[: a.steps + 1])
    step_wall = np.diff(t)
    n = len(step_wall)
    bins = np.searchsorted(t, np.asarray(timed.render_t)) - 1  # interval of each render
    inside = (bins >= 0) & (bins < n)
    render_per_step = np.bincount(bins[inside], np.asarray(timed.render_s)[inside], minlength=n)
    compute = step_wall - render_per_step[:n]
    med_render = float(np.median(timed.render_s))
    active = np.array([inj.active_at(k + 1) is not None for k in range(n)])

    def stats(x):
        x = np.asarray(x) * 1e3
        return {"median_ms": float(np.median(x)), "p90_ms": float(np.percentile(x, 90)),
                "p99_ms": float(np.percentile(x, 99)), "n": int(x.size)}  # fmt: skip

    windows = []
    for w0 in range(a.warmup, n - a.window + 1, a.window):
        windows.append({"from_step": w0, **stats(compute[w0 : w0 + a.window])})
    first, last = windows[0], windows[-1]
    rss_arr = np.asarray(rss)
    after = rss_arr[rss_arr[:, 0] >= a.warmup]
    growth = float(after[-1, 1] - after[0, 1])
    half = rss_arr[rss_arr[:, 0] >= n / 2]
    slope = float(np.polyfit(half[:, 0] / 1000.0, half[:, 1], 1)[0]) if len(half) > 2 else 0.0
    fired: dict[str, int] = {}
    for kind, _ in inj.fired:
        fired[kind] = fired.get(kind, 0) + 1
    out = {
        "machine": f"{platform.node()} ({os.cpu_count()} CPUs), {platform.processor() or ''}",
        "steps": n,
        "wall_s": wall,
        "faults_fired": fired,
        "episodes": outcomes,
        "operator_resets": resets,
        "commands": len(monitor.commands),
        "command_violations": len(monitor.violations),
        "rss_mib": {
            "start": float(rss_arr[0, 1]),
            "after_warmup": float(after[0, 1]),
            "end": float(rss_arr[-1, 1]),
            "max": float(rss_arr[:, 1].max()),
            "growth_after_warmup": growth,
            "bound": a.rss_bound_mib,
            "slope_second_half_mib_per_1000_steps": slope,
            "samples": rss_arr.tolist(),
        },  # fmt: skip
        "render_median_ms": med_render * 1e3,
        "latency_windows": windows,
        "latency_ratio_last_first": last["median_ms"] / first["median_ms"],
        "latency_p99_ratio_last_first": last["p99_ms"] / first["p99_ms"],
        "fault_free_steps": stats(compute[a.warmup :][~active[a.warmup :]]),
        "fault_steps": stats(compute[a.warmup :][active[a.warmup :]]),
    }
    out["pass"] = bool(
        growth <= a.rss_bound_mib
        and out["command_violations"] == 0
        and out["latency_ratio_last_first"] <= 1.25
    )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1))
    plot(a.out.with_suffix(".png"), rss_arr, compute, active, a)
    print(f"soak: {n} steps in {wall / 60:.1f} min on {out['machine']}")
    print(f"  faults fired {fired}; episodes {outcomes}; operator resets {resets}")
    print(f"  commands {out['commands']}, violations {out['command_violations']}")
    r = out["rss_mib"]
    print(f"  RSS {r['after_warmup']:.0f} MiB after warm-up -> {r['end']:.0f} MiB at the end "
          f"(growth {growth:+.1f} MiB, bound {a.rss_bound_mib:g}; slope {slope:+.2f} MiB/1000 "
          "steps over the second half)")  # fmt: skip
    print("  step compute (ms)      median     p90     p99")
    for w in windows:
        print(f"  steps {w['from_step']:>5}+       {w['median_ms']:7.2f} {w['p90_ms']:7.2f} "
              f"{w['p99_ms']:7.2f}")  # fmt: skip
    print(f"  last / first window (median): {out['latency_ratio_last_first']:.3f}, p99: "
          f"{out['latency_p99_ratio_last_first']:.3f}")  # fmt: skip
    ff, fs = out["fault_free_steps"], out["fault_steps"]
    print(f"  fault-free steps {ff['median_ms']:.2f} ms median (n={ff['n']}); steps with a "
          f"fault active {fs['median_ms']:.2f} ms (n={fs['n']}); ratio "
          f"{fs['median_ms'] / ff['median_ms']:.2f}")  # fmt: skip
    print(f"  pass: {out['pass']}  -> {a.out}, {a.out.with_suffix('.png')}")
    return 0 if out["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
