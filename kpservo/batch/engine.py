"""The batch engine: single-world kernels vmapped over worlds, jitted, sharded over devices.

``make_engine(EngineConfig(...)) -> Engine`` with ``identify``, ``identify_oracle``, ``servo``,
``run`` and, for the benchmark path, ``servo_init`` / ``advance`` (donated fixed-length chunks)
/ ``finish``. Each entry point vmaps one kernel of ``kpservo.batch.kernels.WorldKernels`` over
B worlds, is jitted once (per EngineConfig, and per step count for ``advance``), and is split
over every local device along the world axis (``shard_map``: worlds never talk to each other,
so each device runs its shard with no communication).

Static sizes (N keypoints, H hypotheses, substeps, steps) live in ``EngineConfig`` (one
compile per config); what sweeps vary is the traced ``SweepParams``, whose leaves may be
scalars or (B,) per world, so one compile serves a sweep and one batch may hold several sweep
cells.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from kpservo.batch.exported import ExportStore, FlatProgram, export_dir, program_key
from kpservo.batch.kernels import WorldKernels
from kpservo.batch.params import EngineConfig, SweepParams, make_params
from kpservo.batch.state import IdentResult, ServoCarry, ServoMetrics, ServoProblem, metrics_dict

WORLD_AXIS = "worlds"


def _broadcast_params(params: SweepParams, b: int) -> SweepParams:
    def leaf(x):
        x = jnp.asarray(x)
        if x.ndim == 0:
            return jnp.broadcast_to(x, (b,))
        if x.shape[0] != b:
            raise ValueError(
                f"SweepParams leaves must be scalars or have a leading axis of B={b}, "
                f"got shape {x.shape}"
            )
        return x

    return jax.tree_util.tree_map(leaf, params)


def _as_keys(keys) -> jax.Array:
    keys = jnp.asarray(keys) if not isinstance(keys, jax.Array) else keys
    if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
        if keys.ndim != 1:
            raise ValueError(f"keys must be a (B,) key array, got shape {keys.shape}")
        return keys
    if keys.ndim == 2 and keys.dtype == jnp.uint32:
        return jax.random.wrap_key_data(keys)
    raise ValueError(
        f"keys must be a (B,) typed key array (jax.random.split(jax.random.key(s), B)) or "
        f"(B, 2) uint32 raw keys, got {keys.shape} {keys.dtype}"
    )


class Engine:
    """Jitted, vmapped, sharded identification and servo rollouts (build with ``make_engine``).

    Public methods take ``keys`` (B,) (one per world; B a multiple of the device count) and an
    optional ``SweepParams`` (default ``default_params()``).
    """

    def __init__(self, config: EngineConfig, devices: Sequence[jax.Device] | None = None):
        self.config = config
        self.kernels = WorldKernels(config)  # one world's rollouts, vmapped by every entry point
        self.world = self.kernels.world
        self.observer = self.kernels.observer
        self.devices = list(jax.devices() if devices is None else devices)
        if not self.devices:
            raise ValueError("no devices to run on")
        self.mesh = Mesh(np.array(self.devices), (WORLD_AXIS,))
        self.sharding = NamedSharding(self.mesh, P(WORLD_AXIS))
        self._jit: dict = {}  # entry point -> its jitted (and sharded) program
        self._compiled: dict = {}  # input signature -> run's compiled (identify, servo)

    # ---- setup helpers ---------------------------------------------------------------------

    @property
    def num_devices(self) -> int:
        return len(self.devices)

    def default_params(self, **overrides) -> SweepParams:
        """``make_params(**overrides)``: the paper's gains, the default tracker profile."""
        return make_params(**overrides)

    def _distribute(self, fn, num_args: int, donate: tuple[int, ...] = ()):
        """jit(fn) with every argument and output sharded along the world axis."""
        n = self.num_devices
        if n == 1:
            return jax.jit(fn, donate_argnums=donate)
        spec = P(WORLD_AXIS)
        mapped = jax.shard_map(
            fn,
            mesh=self.mesh,
            in_specs=(spec,) * num_args,
            out_specs=spec,
            check_vma=False,
        )
        return jax.jit(
            mapped,
            in_shardings=(self.sharding,) * num_args,
            out_shardings=self.sharding,
            donate_argnums=donate,
        )

    def _prepare(self, keys, params) -> tuple[jax.Array, SweepParams]:
        keys = _as_keys(keys)
        b = keys.shape[0]
        if b % self.num_devices != 0:
            raise ValueError(
                f"the number of worlds B={b} must be a multiple of the device count "
                f"{self.num_devices} (the world axis is split evenly over devices)"
            )
        params = self.default_params() if params is None else params
        params = _broadcast_params(params, b)
        if self.num_devices > 1:
            keys = jax.device_put(keys, self.sharding)
            params = jax.device_put(params, self.sharding)
        return keys, params

    # ---- batched, jitted, sharded entry points ---------------------------------------------
    # One jit per entry point, each compiled once per EngineConfig (and per step count for
    # ``advance``); SweepParams are traced, so a sweep reuses the compiled code.

    def _batched(self, name, kernel, num_args: int, donate: tuple[int, ...] = ()):
        """The jitted, sharded ``vmap(kernel)`` of entry point ``name`` (built once)."""
        if name not in self._jit:
            self._jit[name] = self._distribute(jax.vmap(kernel), num_args, donate)
        return self._jit[name]

    def identify(self, keys, params: SweepParams | None = None) -> IdentResult:
        """Identification rollouts of B worlds. keys: (B,) -> IdentResult with leading axis B."""
        keys, params = self._prepare(keys, params)
        return self._batched("identify", self.kernels.identify, 2)(keys, params)

    def identify_oracle(self, keys, params: SweepParams | None = None) -> IdentResult:
        """Ground-truth identification of the same worlds as ``identify(keys)`` (see
        ``WorldKernels.identify_oracle``). keys: (B,) -> IdentResult (B,)."""
        keys, params = self._prepare(keys, params)
        return self._batched("identify_oracle", self.kernels.identify_oracle, 2)(keys, params)

    def servo(self, keys, ident: IdentResult, params: SweepParams | None = None) -> ServoMetrics:
        """Servo rollouts (``servo_steps`` steps) of identified worlds -> ServoMetrics (B,)."""
        keys, params = self._prepare(keys, params)
        return self._servo_jit()(keys, ident, params)

    def _servo_jit(self):
        steps = self.config.servo_steps
        return self._batched("servo", lambda k, i, p: self.kernels.servo(k, i, p, steps), 3)

    def run(self, keys, params: SweepParams | None = None) -> dict[str, np.ndarray]:
        """Identification then servo for B worlds -> {metric: (B,)}.

        Each world's key is split in two (identification, servo), as ``WorldKernels.run``
        does. Two programs (``identify`` and ``servo``), compiled on their first call for a
        given batch shape (``compile_run``; on an accelerator side by side in two threads: XLA
        compiles one program on mostly one thread, and the two take comparable times). Units:
        metres, degrees.
        """
        keys, params = self._prepare(keys, params)
        k_ident, k_servo = self._split_keys(keys)
        ident_fn, servo_fn = self._run_programs(k_ident, k_servo, params)
        ident = ident_fn(k_ident, params)
        return metrics_dict(ident, servo_fn(k_servo, ident, params))

    def _split_keys(self, keys: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self._batched("split", self.kernels.run_keys, 1)(keys)

    def _run_programs(self, k_ident, k_servo, params):
        """The compiled identify and servo programs for these shapes (built once per shape)."""
        sig = (
            jax.tree_util.tree_structure((k_ident, params)),
            tuple((x.shape, str(x.dtype)) for x in jax.tree_util.tree_leaves((k_ident, params))),
        )
        if sig not in self._compiled:
            self._compiled[sig] = self.compile_run(k_ident, k_servo, params)
        return self._compiled[sig]

    def compile_run(self, k_ident, k_servo, params, parallel: bool | None = None):
        """Lower and compile ``identify`` and ``servo`` for these (abstract or concrete)
        inputs -> (identify, servo) compiled callables. ``parallel`` (default: on an
        accelerator, not on the CPU) compiles the two in two threads; on the CPU the compiles
        compete with the program's own threads and sequential was faster (118 s against 182 s
        for the small ablation on 2 cores)."""
        ident_jit = self._batched("identify", self.kernels.identify, 2)
        servo_jit = self._servo_jit()
        if parallel is None:
            parallel = self.devices[0].platform != "cpu"
        store_dir = export_dir()
        if store_dir is not None and self.num_devices == 1:
            try:
                return self._compile_run_exported(
                    ExportStore(store_dir), ident_jit, servo_jit, k_ident, k_servo, params, parallel
                )
            except Exception as err:  # export is a speed-up only: compile as without it
                warnings.warn(
                    f"exported programs unavailable ({err}); tracing instead", stacklevel=2
                )
        ident_shape = jax.eval_shape(ident_jit, k_ident, params)
        lowered_ident = ident_jit.lower(k_ident, params)
        lowered_servo = servo_jit.lower(k_servo, ident_shape, params)
        return _compile_pair(lowered_ident, lowered_servo, parallel)

    def _compile_run_exported(
        self, store, ident_jit, servo_jit, k_ident, k_servo, params, parallel
    ):
        """``compile_run`` through the export store (``kpservo.batch.exported``): each program is
        read back when this config, these shapes and these sources exported it before."""
        # A device's platform says "gpu" where export's lowering platform is "cuda"/"rocm": the
        # default backend's lowering platform unless the engine runs elsewhere (the CPU).
        dev = self.devices[0].platform
        platform = None if dev == jax.default_backend() else dev
        static = repr(self.config)
        ident_args = (k_ident, params)
        key = program_key("identify", static, ident_args, self.devices)
        lo_i, ident_shape, hit_i = store.lower(key, ident_jit, ident_args, platform)
        servo_args = (k_servo, ident_shape, params)
        key = program_key("servo", static, servo_args, self.devices)
        lo_s, servo_shape, hit_s = store.lower(key, servo_jit, servo_args, platform)
        c_i, c_s = _compile_pair(lo_i, lo_s, parallel)
        return (FlatProgram(c_i, ident_args, ident_shape, hit_i),
                FlatProgram(c_s, servo_args, servo_shape, hit_s))  # fmt: skip

    # ---- benchmark path: init, donated fixed-length chunks, metrics -------------------------

    def servo_init(self, keys, ident: IdentResult, params: SweepParams | None = None):
        """Draw start/goal, measure q*, build PD -> (ServoProblem, ServoCarry), batched."""
        keys, params = self._prepare(keys, params)
        return self._batched("servo_init", self.kernels.servo_init, 3)(keys, ident, params)

    def advance(self, problem: ServoProblem, carry: ServoCarry, num_steps: int) -> ServoCarry:
        """``num_steps`` closed-loop steps of every world. ``carry`` is DONATED (its buffers
        hold the result; do not use it afterwards)."""
        num_steps = int(num_steps)
        one = lambda p, c: self.kernels.advance(p, c, num_steps)
        fn = self._batched(("advance", num_steps), one, 2, donate=(1,))
        with warnings.catch_warnings():
            # Zero-size MJX fields (no contacts, no equality rows) cannot be donated; harmless.
            warnings.filterwarnings("ignore", "Some donated buffers were not usable")
            return fn(problem, carry)

    def finish(self, problem: ServoProblem, carry: ServoCarry) -> ServoMetrics:
        """Per-world ServoMetrics from a carry (batched)."""
        return self._batched("finish", self.kernels.finish, 2)(problem, carry)


def _compile_pair(a, b, parallel: bool):
    """Compile two lowered programs -> (compiled a, compiled b), in two threads if
    ``parallel`` (XLA compiles one program on mostly one thread)."""
    if not parallel:
        return a.compile(), b.compile()
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:
        fa, fb = pool.submit(a.compile), pool.submit(b.compile)
        return fa.result(), fb.result()


def make_engine(
    config: EngineConfig | None = None, devices: Sequence[jax.Device] | int | None = None
) -> Engine:
    """Build the batch engine (impure setup happens here, once: MJCF, put_model).

    Args:
        config: static engine configuration (default ``EngineConfig()``).
        devices: devices to shard the world axis over: a list, a count (the first n of
            ``jax.devices()``), or None for all local devices.
    """
    config = EngineConfig() if config is None else config
    if isinstance(devices, int):
        avail = jax.devices()
        if not 1 <= devices <= len(avail):
            raise ValueError(f"asked for {devices} devices, {len(avail)} available")
        devices = avail[:devices]
    return Engine(config, devices)
