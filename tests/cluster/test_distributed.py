"""The batch engine across processes (kpservo.batch.distributed): two CPU processes joined by
jax.distributed give the per-world results of one process; where the coordinator, count and
id come from; the merge of the shards."""

from __future__ import annotations

import csv
import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from clusterkit import APP, ROOT, TINY, ablate, app_env

from kpservo.batch.distributed import DistributedConf, first_host, merge_shards, resolve

pytestmark = pytest.mark.cluster

# Per-world outcomes that must agree exactly; every other column is a float metric.
DISCRETE = ("cell", "world", "d_t", "d_r", "dims_correct", "fit_ok", "converged",
            "steps_to_converge", "steps_to_done", "ident_ransac_failures", "ransac_failures",
            "goal_ok", "controlled")  # fmt: skip


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rows(path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _two_processes(out, cache) -> None:
    """ablate.py as two processes of one jax.distributed job (flags), coordinator on loopback."""
    port = _free_port()
    procs = []
    for pid in (0, 1):
        cmd = [sys.executable, str(APP), *TINY, "cell.gains=paper", f"hydra.run.dir={out}",
               f"jax_cache_dir={cache}", "distributed.enabled=true",
               f"distributed.coordinator=127.0.0.1:{port}", "distributed.num_processes=2",
               f"distributed.process_id={pid}", "distributed.timeout_s=120"]  # fmt: skip
        procs.append(subprocess.Popen(cmd, env=app_env(), cwd=ROOT, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True))  # fmt: skip
    logs = []
    for p in procs:
        try:
            logs.append(p.communicate(timeout=900)[0])
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log[-6000:]


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory, xla_cache) -> Path:
    out = tmp_path_factory.mktemp("distributed") / "two"
    _two_processes(out, xla_cache)
    return out


def test_two_processes_equal_one_process(two_process_run, joblib_sweep, tmp_path, xla_cache):
    out = two_process_run
    # each process computed and wrote its own half of the worlds; process 0 merged them
    for pid in (0, 1):
        info = json.loads((out / f"process-{pid}.json").read_text())
        assert (info["process_id"], info["num_processes"], info["devices"]) == (pid, 2, 2)
        with np.load(out / "shards" / f"chunk-0000.process-{pid}.npz") as z:
            assert sorted(z["world_index"]) == list(range(4 * pid, 4 * pid + 4))
    # One process over the same mesh (two host devices, 4 worlds each): identical to the last
    # digit, every world and every column.
    one = tmp_path / "one_process_two_devices"
    ablate([*TINY, "cell.gains=paper", f"hydra.run.dir={one}"], xla_cache,
           env={"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})  # fmt: skip
    assert (one / "results.csv").read_text() == (out / "results.csv").read_text()
    assert _rows(one / "results.csv") and len(_rows(one / "results.csv")) == 8
    # One process on one device (8 worlds on it): every discrete outcome the same; floats differ
    # by float32 round-off (XLA vectorises 8 worlds differently from 4), grown through the
    # closed loop (0.2 % at most on the full smoke ablation).
    a_rows, b_rows = _rows(joblib_sweep / "0" / "results.csv"), _rows(out / "results.csv")
    assert len(a_rows) == len(b_rows) == 8 and list(a_rows[0]) == list(b_rows[0])
    for a, b in zip(a_rows, b_rows, strict=True):
        for k in a:
            if k in DISCRETE or not _is_float(a[k]):
                assert a[k] == b[k], (k, a, b)
            else:
                # Angles also get 0.01 deg absolute: a small one (the plane's axis error,
                # ~0.1 deg) moves by thousandths when round-off flips one frame's inlier
                # decision (seen: 0.1342 vs 0.1308 once RANSAC's scoring lost its platform
                # branch), far below what any metric here resolves.
                tol = 1e-2 if k.endswith("_deg") else 1e-5
                assert float(b[k]) == pytest.approx(float(a[k]), rel=2e-2, abs=tol), (k, a, b)
    s1 = json.loads((joblib_sweep / "0" / "summary.json").read_text())
    s2 = json.loads((out / "summary.json").read_text())
    for r1, r2 in zip(s1, s2, strict=True):
        for k in ("successes", "success_rate", "dims_correct_rate", "median_steps"):
            assert r1[k] == r2[k] or (np.isnan(r1[k]) and np.isnan(r2[k])), k
    assert (out / "summary.csv").is_file()  # aggregated once, by process 0


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def test_first_host_of_slurm_node_lists():
    assert first_host("node001") == "node001"
    assert first_host("node001,gpu2") == "node001"
    assert first_host("node[003-006,9],gpu1") == "node003"
    assert first_host("gpu-a[12,14]") == "gpu-a12"


def test_resolve_from_flags_and_from_slurm():
    conf = DistributedConf(enabled=True, coordinator="127.0.0.1:1234", num_processes=2,
                           process_id=1)  # fmt: skip
    info = resolve(conf, env={})
    assert (info.coordinator, info.num_processes, info.process_id, info.source) == (
        "127.0.0.1:1234", 2, 1, "flags")  # fmt: skip
    env = {"SLURM_NTASKS": "8", "SLURM_PROCID": "5", "SLURM_STEP_NODELIST": "gpu[07-08]",
           "SLURM_JOB_ID": "4242"}  # fmt: skip
    info = resolve(DistributedConf(enabled=True), env=env)
    assert (info.num_processes, info.process_id, info.source) == (8, 5, "slurm")
    assert info.coordinator == f"gpu07:{4242 % 4096 + 65535 - 4095}"  # JAX's own port rule
    info = resolve(DistributedConf(enabled=True, port=9999, process_id=0), env=env)
    assert (info.coordinator, info.process_id) == ("gpu07:9999", 0)
    with pytest.raises(ValueError, match="distributed.coordinator"):
        resolve(DistributedConf(enabled=True), env={})
    with pytest.raises(ValueError, match="process_id=3"):
        resolve(DistributedConf(coordinator="h:1", num_processes=2, process_id=3), env={})


def test_merge_shards_puts_every_world_once_and_refuses_gaps(tmp_path):
    for pid, idx in ((0, [0, 1]), (1, [2, 3])):
        np.savez(tmp_path / f"chunk-0000.process-{pid}.npz", world_index=np.array(idx),
                 converged=np.array(idx) % 2 == 0, err=np.array(idx, np.float32) / 10)  # fmt: skip
    m = merge_shards(tmp_path, 0, 2, 4)
    assert m["converged"].tolist() == [True, False, True, False]
    assert m["err"].tolist() == pytest.approx([0.0, 0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="not exactly"):
        merge_shards(tmp_path, 0, 2, 5)
    with pytest.raises(ValueError, match="shards missing"):
        merge_shards(tmp_path, 0, 3, 4)


def test_submitit_local_two_tasks_are_one_engine(tmp_path, xla_cache, two_process_run):
    """hydra-submitit-launcher, local executor, 2 tasks: the tasks find each other through
    submitit's environment (no flags) and give the flag-started pair's results exactly."""
    pytest.importorskip("submitit", reason="submitit not installed (pip install -e '.[cluster]')")
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher",
                        reason="hydra-submitit-launcher not installed")  # fmt: skip
    out = tmp_path / "sub2"
    ablate(["-m", *TINY, "cell.gains=paper", "hydra/launcher=local_submitit",
            "hydra.launcher.tasks_per_node=2", "distributed.enabled=true",
            "distributed.timeout_s=120", f"hydra.sweep.dir={out}"], xla_cache)  # fmt: skip
    infos = [json.loads((out / "0" / f"process-{p}.json").read_text()) for p in (0, 1)]
    assert [(i["process_id"], i["source"]) for i in infos] == [(0, "submitit"), (1, "submitit")]
    assert infos[0]["coordinator"].startswith("127.0.0.1:")
    job = (out / "0" / "results.csv").read_text()
    assert job == (two_process_run / "results.csv").read_text()
    assert len(list(out.glob(".submitit/*/*_[01]_log.out"))) == 2  # a log per task
