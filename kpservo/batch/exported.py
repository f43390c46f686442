"""Lowered engine programs kept across processes, so that a warm run skips tracing.

JAX's persistent compilation cache is keyed by the lowered program, so even a warm run traces
and lowers every program before the cache can answer. For the engine's two large programs
(``identify`` and ``servo``) that is most of a warm job's first chunk: on this 2-core machine
about 5 s to trace and 1.7 s to lower ``identify``, and 4.9 + 0.9 s for ``servo`` (B = 256,
default config). ``ExportStore`` keeps each program as a serialized ``jax.export.Exported``
(StableHLO and its signature): a later process with the same sources, config, input shapes,
devices and library versions reads it back instead of tracing, and compiles
``jax.jit(exported.call)``, the same program the first process compiled, so the persistent
cache answers that compile.

The key (``program_key``) is a SHA-256 of everything that can change the traced program
without changing its inputs' shapes: the text of every ``kpservo`` source file, the JAX, jaxlib
and MuJoCo versions, the program's name and static config, the flattened inputs' shapes,
dtypes and tree, the platform, device kind and count, and ``XLA_FLAGS``. A stale or unreadable
entry is never used: it is exported again and overwritten. The store is on wherever the
compilation cache is (``kpservo.batch.ablation.job.enable_compilation_cache`` puts it in an
``exported/`` folder beside the cache) and only for single-device engines (an export records
its shardings against a device count; several devices compile as before).
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import warnings
from pathlib import Path

import jax

_STORE_DIR: Path | None = None


def set_export_dir(path: str | os.PathLike | None) -> None:
    """Where the engine keeps its exported programs (None: nowhere, trace every process)."""
    global _STORE_DIR
    _STORE_DIR = None if path is None else Path(os.path.expanduser(path))


def export_dir() -> Path | None:
    """The folder set by ``set_export_dir`` (None when the store is off)."""
    return _STORE_DIR


@functools.cache
def source_digest() -> str:
    """SHA-256 over the relative paths and contents of every ``kpservo/**/*.py`` file."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def program_key(name: str, static: str, args, devices) -> str:
    """The store key of program ``name`` with static config text ``static`` on ``args``."""
    import jaxlib
    import mujoco

    leaves, tree = jax.tree_util.tree_flatten(args)
    dev = devices[0]
    parts = [
        "kpservo-exported-v1",
        source_digest(),
        f"jax {jax.__version__} jaxlib {jaxlib.__version__} mujoco {mujoco.__version__}",
        name,
        static,
        str(tree),
        # a key array's dtype text names its implementation (key<fry>, key<rbg>)
        ";".join(f"{tuple(x.shape)}:{x.dtype}" for x in leaves),
        f"{dev.platform} {getattr(dev, 'device_kind', '')} x{len(devices)}",
        os.environ.get("XLA_FLAGS", ""),
    ]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


class ExportStore:
    """Serialized ``Exported`` programs in one folder, one ``<key>.jexp`` file each."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def path(self, key: str) -> Path:
        return self.root / f"{key}.jexp"

    def _load(self, key: str):
        p = self.path(key)
        if not p.exists():
            return None
        try:
            blob = pickle.loads(p.read_bytes())
            exp = jax.export.deserialize(bytearray(blob["exported"]))
            return exp, blob["out_tree"]
        except Exception as err:  # a truncated or foreign file: export again
            warnings.warn(f"ignoring unreadable exported program {p} ({err})", stacklevel=3)
            return None

    def _save(self, key: str, exp, out_tree) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        blob = pickle.dumps({"exported": bytes(exp.serialize()), "out_tree": out_tree})
        tmp = self.path(key).with_suffix(f".tmp{os.getpid()}")
        tmp.write_bytes(blob)
        os.replace(tmp, self.path(key))

    def lower(self, key: str, fn, args, platform: str | None = None):
        """``fn`` (a jitted function of the pytree ``args``) as a lowered program through its
        export -> (lowered, output shapes as a pytree of ShapeDtypeStruct, loaded: bool).

        ``platform``: the lowering platform (``"cpu"``, ``"cuda"``, ...; None: the default
        backend's). The lowered program takes and returns flat leaf lists: compile it and
        wrap it in ``FlatProgram`` to call it with pytrees."""
        leaves, in_tree = jax.tree_util.tree_flatten(args)
        found = self._load(key)
        if found is None:
            trees = []

            def flat(*xs):
                out, tree = jax.tree_util.tree_flatten(
                    fn(*jax.tree_util.tree_unflatten(in_tree, xs))
                )
                trees.append(tree)  # traced once: the output's structure, without a 2nd trace
                return out

            specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
            platforms = None if platform is None else (platform,)
            exp = jax.export.export(jax.jit(flat), platforms=platforms)(*specs)
            out_tree = trees[0]
            self._save(key, exp, out_tree)
        else:
            exp, out_tree = found
        lowered = jax.jit(exp.call).lower(*leaves)
        outs = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in exp.out_avals]
        return lowered, jax.tree_util.tree_unflatten(out_tree, outs), found is not None


class FlatProgram:
    """A compiled flat-leaf program (``ExportStore.lower``) called with the pytree inputs it
    was lowered for (``args``, concrete or abstract) and returning its pytree outputs
    (``out_shape``)."""

    def __init__(self, compiled, args, out_shape, loaded: bool):
        self.compiled, self.loaded = compiled, loaded
        self.in_tree = jax.tree_util.tree_structure(args)
        self.out_tree = jax.tree_util.tree_structure(out_shape)

    def __call__(self, *args):
        leaves, tree = jax.tree_util.tree_flatten(args)
        if tree != self.in_tree:
            raise ValueError(
                f"inputs of structure {tree} do not match the program's {self.in_tree}"
            )
        return jax.tree_util.tree_unflatten(self.out_tree, self.compiled(*leaves))
