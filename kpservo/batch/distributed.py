"""The batch engine across processes: one job, several processes, JAX's own runtime.

    python experiments/ablate.py distributed.enabled=true \\
        distributed.coordinator=127.0.0.1:12355 distributed.num_processes=2 distributed.process_id=0
    (the same with process_id=1 in a second shell; on Slurm: srun python experiments/ablate.py
    distributed.enabled=true, and coordinator, count and id come from the Slurm environment)

Every process calls ``jax.distributed.initialize`` (``initialize``), then builds the same
Engine over ``jax.devices()``, which now lists every process's devices: one mesh over all of
them, the world axis sharded over it (``shard_map``: worlds never communicate, so the only
cross-process traffic is ``device_put``'s equality check of the inputs and the barriers, both
through JAX's CPU collectives, gloo, on CPU). Each process computes the worlds on its own
devices and writes them as a shard file (``shards/chunk-C.process-P.npz``: the global world
indices and the per-world metrics); after a barrier process 0 merges the shards of every
chunk into the job's ``results.csv`` and ``summary.json``, exactly as one process would have
(``ablation.run_job`` does the bookkeeping; this module only swaps in the engine). The output
directory must therefore be shared between the processes (it is on a Slurm cluster).

Where process 0's address, the process count and this process's id come from, first match
wins: the ``DistributedConf`` fields; a submitit job (``submitit.JobEnvironment``: Slurm or
submitit's local executor with ``tasks_per_node`` > 1); the Slurm environment (``SLURM_PROCID``,
``SLURM_NTASKS``, the first host of ``SLURM_STEP_NODELIST``; port ``port`` or, as JAX does,
one derived from ``SLURM_JOB_ID``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("kpservo.distributed")


@dataclasses.dataclass
class DistributedConf:
    """``distributed`` of experiments/ablate.py: one job over several processes."""

    enabled: bool = False  # off: one process over its local devices (the default)
    coordinator: str | None = None  # process 0's host:port (None: from submitit / Slurm)
    port: int | None = None  # coordinator port when the host comes from the environment
    num_processes: int | None = None  # None: submitit's task count / SLURM_NTASKS
    process_id: int | None = None  # None: submitit's global rank / SLURM_PROCID
    cpu_collectives: str = "gloo"  # jax_cpu_collectives_implementation (gloo or mpi)
    timeout_s: int = 300  # wait for every process at start-up and at shutdown, seconds


@dataclasses.dataclass(frozen=True)
class ProcessInfo:
    """Where this process stands in the job (what ``jax.distributed.initialize`` gets)."""

    coordinator: str  # host:port of process 0
    num_processes: int
    process_id: int
    source: str  # "flags", "submitit" or "slurm": where the values came from


# ---------------------------------------------------------------------------------------------
# Who am I: flags, submitit, Slurm
# ---------------------------------------------------------------------------------------------


def first_host(nodelist: str) -> str:
    """The first host of a Slurm node list: 'node[003-006,9],gpu1' -> 'node003'."""
    nodelist = nodelist.strip()
    m = re.match(r"([^,\[]+)(\[([^\]]+)\])?", nodelist)
    if not m or not m.group(1):
        raise ValueError(f"cannot parse the Slurm node list {nodelist!r}")
    prefix, ranges = m.group(1), m.group(3)
    if ranges is None:
        return prefix
    return prefix + re.split(r"[,-]", ranges)[0]


def _job_port(job_id: str) -> int:
    # JAX's own choice for Slurm (jax._src.clusters.slurm_cluster): the job id in the ephemeral
    # range, so that every task of a job agrees without talking.
    return int(job_id) % 2**12 + (65535 - 2**12 + 1)


def resolve(conf: DistributedConf, env=None) -> ProcessInfo:
    """The coordinator, process count and id of this process (see the module docstring).
    Missing values are a ValueError that names what to set."""
    env = os.environ if env is None else env
    coord, n, pid, source = conf.coordinator, conf.num_processes, conf.process_id, "flags"
    if None in (coord, n, pid) and "SUBMITIT_EXECUTOR" in env:
        import submitit

        je = submitit.JobEnvironment()
        local = env["SUBMITIT_EXECUTOR"] == "local"  # submitit's local executor: this machine
        host = "127.0.0.1" if local else je.hostnames[0]
        job_id = env.get("SUBMITIT_LOCAL_JOB_ID" if local else "SLURM_JOB_ID")
        port = conf.port or (_job_port(job_id) if job_id else None)
        coord = coord or (f"{host}:{port}" if port else None)
        n = je.num_tasks if n is None else n
        pid = je.global_rank if pid is None else pid
        source = "submitit"
    elif None in (coord, n, pid) and "SLURM_NTASKS" in env:
        if coord is None and "SLURM_STEP_NODELIST" in env:
            port = conf.port or _job_port(env["SLURM_JOB_ID"])
            coord = f"{first_host(env['SLURM_STEP_NODELIST'])}:{port}"
        n = int(env["SLURM_NTASKS"]) if n is None else n
        pid = int(env["SLURM_PROCID"]) if pid is None else pid
        source = "slurm"
    missing = [k for k, v in (("coordinator", coord), ("num_processes", n), ("process_id", pid))
               if v is None]  # fmt: skip
    if missing:
        raise ValueError(
            f"distributed.enabled: {', '.join('distributed.' + k for k in missing)} not given "
            "and not found in a submitit or Slurm environment (SLURM_NTASKS, SLURM_PROCID, "
            "SLURM_STEP_NODELIST); pass them, e.g. distributed.coordinator=127.0.0.1:12355 "
            "distributed.num_processes=2 distributed.process_id=0"
        )
    if not (int(n) >= 1 and 0 <= int(pid) < int(n)):
        raise ValueError(f"distributed: process_id={pid} must lie in [0, num_processes={n})")
    if ":" not in str(coord):
        raise ValueError(f"distributed.coordinator={coord!r}: expected host:port")
    return ProcessInfo(str(coord), int(n), int(pid), source)


def initialize(info: ProcessInfo, *, cpu_collectives: str = "gloo", timeout_s: int = 300):
    """``jax.distributed.initialize`` with JAX's CPU collectives on. Call before any JAX
    computation (it fixes the backend). Returns ``jax.devices()``: every process's devices."""
    import jax

    # Without cross-process collectives on CPU, device_put's input check and the barriers
    # below cannot run between CPU processes (jax 0.10: gloo is the default; set it anyway).
    jax.config.update("jax_cpu_collectives_implementation", cpu_collectives)
    host = info.coordinator.rsplit(":", 1)[0].strip("[]")
    # JAX's coordinator listens on every interface unless told; a loopback job keeps it there.
    bind = info.coordinator if host in ("127.0.0.1", "localhost", "::1") else None
    jax.distributed.initialize(
        coordinator_address=info.coordinator,
        num_processes=info.num_processes,
        process_id=info.process_id,
        initialization_timeout=timeout_s,
        # A process that fails leaves the others in a barrier; this bounds the wait.
        shutdown_timeout_seconds=timeout_s,
        coordinator_bind_address=bind,
    )
    devices = jax.devices()
    log.info("process %d/%d (%s, coordinator %s): %d local of %d devices", info.process_id,
             info.num_processes, info.source, info.coordinator, jax.local_device_count(),
             len(devices))  # fmt: skip
    return devices


def is_lead_process() -> bool:
    """False only in a multi-process JAX job on a process other than 0 (which writes)."""
    if "jax" not in sys.modules:
        return True
    import jax

    return jax.process_index() == 0


# ---------------------------------------------------------------------------------------------
# The engine over every process's devices
# ---------------------------------------------------------------------------------------------


def _local_rows(x) -> tuple[np.ndarray, np.ndarray]:
    """A world-sharded global array -> (global world indices, this process's rows)."""
    shards = sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)
    idx = np.concatenate([np.arange(x.shape[0])[s.index[0]] for s in shards])
    return idx, np.concatenate([np.asarray(s.data) for s in shards])


class MultiProcessEngine:
    """What ``ablation.run_job`` needs of an Engine (``num_devices``, ``run``) over a mesh of
    every process's devices. ``run`` writes this process's worlds as a shard file, waits for
    every process, and returns the merged metrics of all worlds (read back from the shards)."""

    def __init__(self, engine, shard_dir: str | Path, process_id: int, num_processes: int):
        self.engine = engine
        self.shard_dir = Path(shard_dir)
        self.process_id = process_id
        self.num_processes = num_processes
        self._chunk = 0

    @property
    def num_devices(self) -> int:
        return self.engine.num_devices

    def _place(self, x):
        """A host value, the same on every process -> a global array sharded by worlds."""
        import jax

        return jax.device_put(np.asarray(x), self.engine.sharding)

    def _place_keys(self, keys):
        # Typed key arrays cannot be device_put onto devices of other processes (jax 0.10):
        # place the raw key data and wrap it in place, with the engine's own sharding, so that
        # the engine's device_put finds them already where they belong.
        import jax

        raw = self._place(jax.random.key_data(keys))
        return jax.jit(jax.random.wrap_key_data, out_shardings=self.engine.sharding)(raw)

    def run(self, keys, params=None) -> dict[str, np.ndarray]:
        import jax
        from jax.experimental import multihost_utils

        from kpservo.batch import metrics_dict

        # Engine.run's key split (identification, servo), done here so that the two public
        # entry points return global arrays (Engine.run converts to NumPy, which a process
        # cannot do for devices it does not own).
        split = jax.vmap(jax.random.split)(keys)
        k_ident, k_servo = (self._place_keys(split[:, i]) for i in (0, 1))
        if params is not None:
            params = jax.tree_util.tree_map(self._place, params)
        ident = self.engine.identify(k_ident, params)
        servo = self.engine.servo(k_servo, ident, params)
        idx, _ = _local_rows(servo.converged)
        local = metrics_dict(*(jax.tree_util.tree_map(lambda x: _local_rows(x)[1], t)
                               for t in (ident, servo)))  # fmt: skip
        c, self._chunk = self._chunk, self._chunk + 1
        self.shard_dir.mkdir(parents=True, exist_ok=True)
        path = self.shard_dir / f"chunk-{c:04d}.process-{self.process_id}.npz"
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, world_index=idx, **local)
        os.replace(tmp, path)  # a reader never sees half a shard
        multihost_utils.sync_global_devices(f"kpservo chunk {c} written")
        return merge_shards(self.shard_dir, c, self.num_processes, int(keys.shape[0]))


def merge_shards(shard_dir: Path, chunk: int, num_processes: int, size: int) -> dict:
    """Every process's shard of one chunk -> {metric: (size,)}; each world exactly once."""
    files = [Path(shard_dir) / f"chunk-{chunk:04d}.process-{p}.npz" for p in range(num_processes)]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise ValueError(f"shards missing (is the output directory shared?): {missing}")
    out: dict[str, np.ndarray] = {}
    seen = np.zeros(size, int)
    for f in files:
        with np.load(f) as z:
            idx = z["world_index"]
            seen[idx] += 1
            for k in z.files:
                if k != "world_index":
                    if k not in out:
                        out[k] = np.zeros((size, *z[k].shape[1:]), z[k].dtype)
                    out[k][idx] = z[k]
    if not np.all(seen == 1):
        raise ValueError(f"chunk {chunk}: worlds {np.flatnonzero(seen != 1)[:8]} not exactly "
                         "once in the shards")  # fmt: skip
    return out


def run_job(conf, out_dir: str | Path, log=print) -> dict[str, Any]:
    """``ablation.run_job`` of ``conf`` over every process of a jax.distributed job.

    Every process runs it; process 0 writes ``results.csv``, ``summary.json`` and
    ``process-0.json``, the others only their shards and ``process-P.json`` (timings)."""
    import jax

    from kpservo.batch import ablation, make_engine

    info = resolve(conf.distributed)
    initialize(info, cpu_collectives=conf.distributed.cpu_collectives,
               timeout_s=conf.distributed.timeout_s)  # fmt: skip
    out = Path(out_dir)
    tag = f"[process {info.process_id}/{info.num_processes}]"
    cells = ablation.expand_cells(conf)
    engine = MultiProcessEngine(
        make_engine(ablation.engine_config(conf, cells[0])),  # all devices of all processes
        out / "shards",
        info.process_id,
        info.num_processes,
    )
    t0 = time.perf_counter()
    lead = info.process_id == 0
    res = ablation.run_job(conf, out if lead else None, engine=engine,
                           log=lambda m: log(f"{tag} {m}"))  # fmt: skip
    from jax.experimental import multihost_utils

    # Nobody leaves before process 0 has written: a Hydra callback of any process may
    # aggregate the directory right after.
    multihost_utils.sync_global_devices("kpservo job written")
    wall = time.perf_counter() - t0
    (out / f"process-{info.process_id}.json").write_text(json.dumps({
        **dataclasses.asdict(info), "wall_s": wall, "local_devices": jax.local_device_count(),
        "devices": jax.device_count(), "chunks": engine._chunk,
    }, indent=2))  # fmt: skip
    log(f"{tag} done in {wall:.1f} s")
    return res
