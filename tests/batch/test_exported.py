"""The export store (kpservo.batch.exported): programs read back instead of traced give the same
results, a changed input or source is a different key, and a broken entry is exported again."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpservo.batch import EngineConfig, make_engine
from kpservo.batch import exported as exported_module
from kpservo.batch.exported import ExportStore, FlatProgram, program_key, set_export_dir


def _fn(key, d):
    noise = jax.random.normal(key, d["x"].shape)
    return {"sum": jnp.sum(d["x"] * d["w"]), "noisy": d["x"] + noise}, d["w"] * 2


def _args(n=5):
    return jax.random.key(3), {"x": jnp.arange(n, dtype=jnp.float32), "w": jnp.float32(0.5)}


def _compile(store, args, key="k"):
    lowered, out_shape, loaded = store.lower(key, jax.jit(_fn), args, "cpu")
    return FlatProgram(lowered.compile(), args, out_shape, loaded), out_shape


def test_a_stored_program_is_read_back_and_gives_the_same_results(tmp_path):
    args = _args()
    first, shape = _compile(ExportStore(tmp_path), args)
    assert not first.loaded and (tmp_path / "k.jexp").exists()
    again, shape2 = _compile(ExportStore(tmp_path), args)
    assert again.loaded
    direct = jax.jit(_fn)(*args)
    for prog in (first, again):
        got = prog(*args)
        assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(direct)
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(direct)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert jax.tree_util.tree_map(lambda s: s.shape, shape) == jax.tree_util.tree_map(
        lambda s: s.shape, shape2
    )
    assert shape[0]["noisy"].shape == (5,) and shape[1].shape == ()


def test_the_key_follows_shapes_static_config_sources_and_devices(monkeypatch):
    devs = jax.devices()[:1]
    base = program_key("p", "cfg", _args(5), devs)
    assert base == program_key("p", "cfg", _args(5), devs)
    assert base != program_key("p", "cfg", _args(6), devs)
    assert base != program_key("p", "cfg2", _args(5), devs)
    assert base != program_key("q", "cfg", _args(5), devs)
    monkeypatch.setattr(exported_module, "source_digest", lambda: "other sources")
    assert base != program_key("p", "cfg", _args(5), devs)


def test_a_broken_entry_is_exported_again(tmp_path):
    args = _args()
    (tmp_path / "k.jexp").write_bytes(b"not a program")
    with pytest.warns(UserWarning, match="unreadable exported program"):
        prog, _ = _compile(ExportStore(tmp_path), args)
    assert not prog.loaded
    assert _compile(ExportStore(tmp_path), args)[0].loaded


def test_inputs_of_another_structure_are_refused(tmp_path):
    prog, _ = _compile(ExportStore(tmp_path), _args())
    key, d = _args()
    with pytest.raises(ValueError, match="do not match"):
        prog(key, {"x": d["x"]})


@pytest.mark.slow
def test_engine_run_through_the_store_equals_the_traced_run(tmp_path):
    cfg = EngineConfig(
        num_keypoints=32, num_hypotheses=16, ident_steps=20, servo_steps=10, reference_frames=3
    )
    keys = jax.random.split(jax.random.key(7), 4)
    try:
        set_export_dir(None)
        traced = make_engine(cfg, devices=1).run(keys)
        set_export_dir(tmp_path)
        runs = []
        for _ in range(2):  # a fresh engine each time: the second reads both programs back
            eng = make_engine(cfg, devices=1)
            runs.append(eng.run(keys))
            progs = next(iter(eng._compiled.values()))
            assert all(isinstance(p, FlatProgram) for p in progs)
            assert [p.loaded for p in progs] == [len(runs) == 2] * 2
    finally:
        set_export_dir(None)
    assert len(list(tmp_path.glob("*.jexp"))) == 2
    for got in runs:
        assert got.keys() == traced.keys()
        for k in traced:
            np.testing.assert_array_equal(got[k], traced[k], err_msg=k)
