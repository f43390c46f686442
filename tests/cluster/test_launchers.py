"""The same two-job sweep through Hydra's submitit (local executor) and Ray (a Ray cluster of
this machine, loopback only) launchers gives the joblib run's results, byte for byte; per-job
logs exist; the aggregate re-runs on a partial sweep."""

from __future__ import annotations

import csv
import shutil
import subprocess
import sys

import pytest
from clusterkit import APP, ROOT, SWEEP, TINY, ablate, app_env

pytestmark = pytest.mark.cluster


def _same_sweep(a, b) -> None:
    # summary.csv has no wall-time column (job_wall_s stays in each job's summary.json)
    assert (a / "summary.csv").read_text() == (b / "summary.csv").read_text()
    for job in ("0", "1"):
        assert (a / job / "results.csv").read_text() == (b / job / "results.csv").read_text()


def _cells(path) -> list[dict]:
    with open(path / "summary.csv") as fh:
        return list(csv.DictReader(fh))


def test_joblib_sweep_is_a_real_reference(joblib_sweep):
    rows = _cells(joblib_sweep)
    assert len(rows) == 4  # 2 jobs (gains) x 2 noise cells
    assert {r["gains"] for r in rows} == {"paper", "soft"}
    assert {r["job"] for r in rows} == {"0", "1"}


def test_submitit_local_sweep_equals_joblib(tmp_path, xla_cache, joblib_sweep):
    pytest.importorskip("submitit", reason="submitit not installed (pip install -e '.[cluster]')")
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher",
                        reason="hydra-submitit-launcher not installed")  # fmt: skip
    out = tmp_path / "submitit"
    ablate(["-m", *TINY, *SWEEP, "hydra/launcher=local_submitit", f"hydra.sweep.dir={out}"],
           xla_cache)  # fmt: skip
    _same_sweep(out, joblib_sweep)
    # per-job logs: submitit's stdout/stderr per job, Hydra's log beside each job's results
    logs = sorted(out.glob(".submitit/*/*_0_log.out"))
    assert len(logs) == 2
    assert all("worlds 8/8" in (out / j / "ablate.log").read_text() for j in ("0", "1"))


def test_ray_local_cluster_sweep_equals_joblib(tmp_path, xla_cache, joblib_sweep):
    pytest.importorskip("ray", reason="ray not installed (pip install -e '.[cluster]')")
    pytest.importorskip("hydra_plugins.hydra_ray_launcher",
                        reason="hydra-ray-launcher not installed")  # fmt: skip
    out = tmp_path / "ray"
    cmd = [sys.executable, str(APP), "-m", *TINY, *SWEEP, "hydra/launcher=ray_local",
           f"hydra.sweep.dir={out}", f"jax_cache_dir={xla_cache}"]  # fmt: skip
    # its own session, so that whatever Ray leaves behind can be ended by this group's id
    proc = subprocess.Popen(
        cmd, env=app_env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, start_new_session=True,
    )  # fmt: skip
    try:
        log, _ = proc.communicate(timeout=900)
    finally:
        _end_group(proc)
    assert proc.returncode == 0, log[-6000:]
    _same_sweep(out, joblib_sweep)
    assert all("worlds 8/8" in (out / j / "ablate.log").read_text() for j in ("0", "1"))


def _end_group(proc) -> None:
    import os
    import signal

    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            continue


def test_aggregate_reruns_on_a_partial_sweep(tmp_path, joblib_sweep):
    part = tmp_path / "partial"
    shutil.copytree(joblib_sweep / "0", part / "0")  # job 1 still running: no summary.json
    (part / "1").mkdir()
    shutil.copy(joblib_sweep / "1" / "ablate.log", part / "1" / "ablate.log")
    proc = subprocess.run([sys.executable, str(APP), "--aggregate", str(part)], env=app_env(),
                          capture_output=True, text=True, timeout=300, cwd=ROOT)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 cells" in proc.stdout
    done = [r for r in _cells(joblib_sweep) if r["job"] == "0"]
    assert _cells(part) == done


@pytest.mark.parametrize(
    "name,plugin,target",
    [
        ("slurm", "hydra_submitit_launcher", "SlurmLauncher"),
        ("local_submitit", "hydra_submitit_launcher", "LocalLauncher"),
        ("ray_cluster", "hydra_ray_launcher", "RayLauncher"),
        ("ray_local", "hydra_ray_launcher", "RayLauncher"),
    ],
)
def test_launcher_configs_compose_and_take_overrides(name, plugin, target):
    pytest.importorskip(f"hydra_plugins.{plugin}", reason=f"{plugin} not installed")
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from kpservo.batch import ablation

    ablation.register_configs()
    GlobalHydra.instance().clear()
    over = {
        "slurm": ["hydra.launcher.partition=gpu", "hydra.launcher.gpus_per_task=1",
                  "hydra.launcher.timeout_min=5"],
        "ray_cluster": ["hydra.launcher.ray.init.address=10.0.0.1:6379"],
    }.get(name, [])  # fmt: skip
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        cfg = compose("ablate", overrides=[f"hydra/launcher={name}", *over],
                      return_hydra_config=True)  # fmt: skip
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith(target)
    if name == "slurm":
        assert (launcher.partition, launcher.gpus_per_task, launcher.timeout_min) == ("gpu", 1, 5)
    if name == "ray_cluster":
        assert launcher.ray.init.address == "10.0.0.1:6379"
        assert launcher.ray.init.object_store_memory is None
    if name == "ray_local":
        assert launcher.ray.init._node_ip_address == "127.0.0.1"
