"""Reading what the device did: kernels of a ``jax.profiler`` trace, op counts of an HLO text.

Used by the speed scripts (``scripts/profile_step.py``, ``scripts/gpu_probe.py``); nothing in
the engine imports it.
"""

from __future__ import annotations

import glob
import os
import re
import tempfile


def device_events(log_dir: str) -> list[tuple[str, float]]:
    """(kernel name, duration µs) of every GPU kernel and copy in the trace under log_dir."""
    files = glob.glob(os.path.join(log_dir, "**", "*.xplane.pb"), recursive=True)
    if not files:
        return []
    from jax.profiler import ProfileData

    pd = ProfileData.from_file(files[0])
    out = []
    for plane in pd.planes:
        if not plane.name.startswith("/device:GPU"):
            continue
        for line in plane.lines:
            # Stream lines hold kernels and copies; skip the derived summary lines.
            if "stream" not in line.name.lower() or "xla" in line.name.lower():
                continue
            for ev in line.events:
                out.append((ev.name, ev.duration_ns / 1e3))
    return out


def traced_kernels(fn, *args) -> list[tuple[str, float]]:
    """Device events of one call ``fn(*args)`` (blocked until ready) under the profiler."""
    import jax

    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            jax.block_until_ready(fn(*args))
        return device_events(d)


def hlo_counts(text: str) -> dict:
    """Op counts of an optimised HLO module's text (fusions, library calls, loops, dots)."""
    return {
        "fusions": len(re.findall(r"= \S+ fusion\(", text)),
        "custom_calls": len(re.findall(r"custom-call\(", text)),
        "while_loops": len(re.findall(r" while\(", text)),
        "sorts": len(re.findall(r" sort\(", text)),
        "dots": len(re.findall(r" dot\(", text)),
        "conditionals": len(re.findall(r" conditional\(", text)),
    }


# Primitives that must not appear inside one engine step: library linear algebra (cuSOLVER /
# cuBLAS calls, several kernels each) and data-dependent control flow (a ``while`` whose trip
# count the compiler cannot know, a ``cond``: each copies its predicate to the host and waits).
# Loops of a static trip count (``scan``; ``fori_loop`` with Python bounds) are allowed: they
# keep the program small. They are not free on a GPU either (an H100 profile shows a predicate
# copy per iteration, docs/engine_speed.md), which the kernel count measured there shows.
# The identification rollout may loop (``while``/``cond`` stay allowed there) but holds no
# library linear algebra either: on a GPU a batched ``svd`` of a tall (T × 3) matrix is one
# cuSOLVER ``gesvd`` call per world (the batched Jacobi solver takes only up to 32 × 32).
LIBRARY_LINALG = frozenset(
    {"lu", "triangular_solve", "cholesky", "eigh", "svd", "qr", "lu_pivots_to_permutation",
     "schur", "eig"}
)  # fmt: skip
FORBIDDEN_IN_STEP = LIBRARY_LINALG | {"while", "cond"}


def _sub_jaxprs(eqn):
    import jax

    for v in eqn.params.values():
        for x in v if isinstance(v, (tuple, list)) else (v,):
            if isinstance(x, jax.extend.core.ClosedJaxpr):
                yield x.jaxpr
            elif isinstance(x, jax.extend.core.Jaxpr):
                yield x


def jaxpr_report(jaxpr) -> dict:
    """What a (closed) jaxpr is made of, sub-jaxprs included: {"equations": total count,
    "primitives": {name: count}, "forbidden": [names in FORBIDDEN_IN_STEP]}.

    A ``cond`` whose index comes from ``platform_index`` (``lax.platform_dependent``) is
    resolved when the program is lowered for one platform, so it is counted as
    "platform_select", not as a conditional.
    """
    import collections

    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    counts: collections.Counter = collections.Counter()

    def walk(jx):
        platform_vars = {
            id(v) for e in jx.eqns if e.primitive.name == "platform_index" for v in e.outvars
        }
        for e in jx.eqns:
            name = e.primitive.name
            if name == "cond" and id(e.invars[0]) in platform_vars:
                name = "platform_select"
            counts[name] += 1
            for sub in _sub_jaxprs(e):
                walk(sub)

    walk(jaxpr)
    return {
        "equations": sum(counts.values()),
        "primitives": dict(counts),
        "forbidden": sorted(n for n in counts if n in FORBIDDEN_IN_STEP),
    }
