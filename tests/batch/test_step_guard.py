"""CPU guard for what a GPU would show: one engine control step has no library linear algebra,
no data-dependent loop or conditional, and stays under a size budget.

On a GPU each ``lu`` / ``triangular_solve`` / ``eigh`` / ``svd`` is a cuSOLVER/cuBLAS call of
several kernels (batched LU, pivots, triangular solves: 830 of the 941 kernels a step had on an
H100 before the LM systems were solved in closed form), and a ``while`` whose trip count XLA
cannot know (or a ``cond``) syncs with the host every iteration. None of that shows in CPU
timings, so the step's jaxpr is walked here instead. Loops of a static trip count (``scan``)
are allowed.

The budgets are the measured sizes of the step at B = 4 (default ``EngineConfig``) with ~15 %
headroom: a feature that grows the step past them has to say why here.
"""

import jax
import pytest

from kpservo.batch import EngineConfig, make_engine, make_params
from kpservo.batch.engine import _broadcast_params
from kpservo.batch.profiling import FORBIDDEN_IN_STEP, LIBRARY_LINALG, hlo_counts, jaxpr_report

# Measured 2026-12-21 (this commit's step, B = 4): 10,292 equations; 1,134 fusions and 0 library
# calls in the CPU-compiled one-step program.
STEP_EQUATION_BUDGET = 12_000
STEP_CPU_FUSION_BUDGET = 1_300


@pytest.fixture(scope="module")
def step_inputs():
    eng = make_engine(EngineConfig(), devices=1)
    params = make_params()
    ident = eng.identify_oracle(jax.random.split(jax.random.key(1), 4), params)
    problem, carry = eng.servo_init(jax.random.split(jax.random.key(2), 4), ident, params)
    return eng, problem, carry


def test_the_step_has_no_library_linear_algebra_nor_data_dependent_control_flow(step_inputs):
    eng, problem, carry = step_inputs
    report = jaxpr_report(jax.make_jaxpr(jax.vmap(eng.kernels.servo_step))(problem, carry))
    assert report["forbidden"] == [], report["forbidden"]
    assert report["equations"] <= STEP_EQUATION_BUDGET, report["equations"]


def test_the_guard_catches_what_it_guards():
    # The walk must see through jit/vmap/scan bodies: a solve, an eigh and a while loop
    # planted inside nested calls are all reported.
    import jax.numpy as jnp

    def f(x):
        def body(c, _):
            A = jnp.eye(3) + c[0] * jnp.ones((3, 3))
            return jnp.linalg.solve(A, c) + jnp.linalg.eigh(A)[0], None

        y, _ = jax.lax.scan(body, x, None, length=2)
        return jax.lax.while_loop(lambda c: c[0] < 10.0, lambda c: c + 1.0, y)

    report = jaxpr_report(jax.make_jaxpr(jax.vmap(jax.jit(f)))(jnp.ones((2, 3))))
    assert {"lu", "triangular_solve", "eigh", "while"} <= set(report["forbidden"])
    assert set(report["forbidden"]) <= FORBIDDEN_IN_STEP


def test_platform_selection_is_not_counted_as_a_conditional():
    import jax.numpy as jnp

    f = lambda x: jax.lax.platform_dependent(x, cpu=jnp.sin, default=jnp.cos)
    report = jaxpr_report(jax.make_jaxpr(f)(1.0))
    assert report["forbidden"] == [] and report["primitives"].get("platform_select") == 1


@pytest.mark.slow
def test_the_compiled_one_step_program_stays_small(step_inputs):
    eng, problem, carry = step_inputs
    text = jax.jit(jax.vmap(eng.kernels.servo_step)).lower(problem, carry).compile().as_text()
    counts = hlo_counts(text)
    assert counts["custom_calls"] == 0, counts
    assert counts["fusions"] <= STEP_CPU_FUSION_BUDGET, counts


def test_identification_has_no_library_linear_algebra():
    eng = make_engine(EngineConfig(), devices=1)
    keys = jax.random.split(jax.random.key(1), 2)
    params = _broadcast_params(make_params(), 2)
    report = jaxpr_report(jax.make_jaxpr(jax.vmap(eng.kernels.identify))(keys, params))
    assert not set(report["primitives"]) & LIBRARY_LINALG, report["primitives"]
