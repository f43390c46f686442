"""experiments/servo_chain.py and what it is built from: the structure score against the truth,
the config's refusals, and the app's documented outputs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


def _compose(*overrides: str):
    from hydra import compose, initialize_config_dir

    from kpservo.pipeline import chain_appconfig

    chain_appconfig.register()
    with initialize_config_dir(config_dir=str(REPO / "conf" / "chain"), version_base=None):
        return compose(config_name="servo_chain", overrides=list(overrides))


@pytest.fixture(scope="module")
def truth_case():
    """arm_rpr's tracks and the model a perfect identification gives (``model_from_truth``)."""
    from kpservo.control.chain_truth import model_from_truth
    from kpservo.sim.chain import arm_rpr
    from kpservo.sim.chain_tracks import chain_tracks
    from kpservo.sim.chain_world import ChainWorld

    config = arm_rpr()
    tr = chain_tracks(config, 0, num_frames=30)
    world = ChainWorld(config)
    try:
        model = model_from_truth(world, tr)
    finally:
        world.close()
    return tr, model


def test_score_of_the_true_model_is_exact(truth_case):
    from kpservo.identify.metrics import score_structure

    tr, model = truth_case
    s = score_structure(model, tr)
    assert s["exact"] and s["groups_ok"] and s["tree_ok"]
    assert s["found_types"] == list(tr.joint_types) == ["revolute", "prismatic", "revolute"]
    assert s["ari"] == pytest.approx(1.0)
    assert np.allclose(s["axis_angle_error_deg"], 0.0, atol=1e-6)
    lines = s["axis_line_distance_m"]
    assert lines[1] is None  # a prismatic joint has no axis line
    assert lines[0] == pytest.approx(0.0, abs=1e-9) and lines[2] == pytest.approx(0.0, abs=1e-9)
    assert s["node_link"] == [0, 1, 2, 3]


def test_score_sees_a_wrong_type_and_a_wrong_tree(truth_case):
    import dataclasses

    from kpservo.identify.metrics import score_structure

    tr, model = truth_case
    wrong_type = list(model.joints)
    wrong_type[1] = dataclasses.replace(wrong_type[1], joint_type="revolute")
    s = score_structure(dataclasses.replace(model, joints=wrong_type), tr)
    assert s["tree_ok"] and not s["exact"]
    assert s["axis_angle_error_deg"][1] is None  # not scored: no edge of the right type
    assert s["axis_angle_error_deg"][0] == pytest.approx(0.0, abs=1e-6)
    # link 3 hung from the base instead of link 2: groups right, tree wrong
    wrong_tree = list(model.joints)
    wrong_tree[2] = dataclasses.replace(wrong_tree[2], parent=0)
    s = score_structure(dataclasses.replace(model, joints=wrong_tree), tr)
    assert s["groups_ok"] and not s["tree_ok"] and not s["exact"]
    assert s["axis_angle_error_deg"][2] is None


def test_chain_app_defaults_build():
    from kpservo.pipeline import chain_appconfig

    built = chain_appconfig.build(_compose())
    assert built["world"].name == "arm_rrr" and built["world"].joint_types == ("revolute",) * 3
    assert built["run"].servos == ("keypoints", "truth_model", "oracle")
    assert built["servo"].focal_px == pytest.approx(built["world"].intrinsics().fx)
    built = chain_appconfig.build(_compose("world=arm_rpr", "oracle=false", "truth_model=false"))
    assert built["world"].joint_types == ("revolute", "prismatic", "revolute")
    assert built["run"].servos == ("keypoints",)


@pytest.mark.parametrize(
    "override, message",
    [
        ("world.name=scara", "chain worlds are"),
        ("observe.num_frames=2", "num_frames"),
        ("observe.depth_sigma_rel=-0.01", "depth_sigma_rel"),
        ("controller.kp=-1", "need kp > 0"),
    ],
)
def test_chain_app_refuses_impossible_values(override, message):
    from kpservo.pipeline import chain_appconfig

    with pytest.raises(ValueError, match=message):
        chain_appconfig.build(_compose(override))


def test_chain_app_schema_refuses_unknown_keys():
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="num_frame"):
        _compose("observe.num_frame=60")


@pytest.mark.slow  # identification and one servo of arm_rpr (≈ 1.5 min on 2 loaded cores)
def test_servo_chain_app_writes_its_outputs(tmp_path):
    env = dict(os.environ, HYDRA_FULL_ERROR="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    cmd = [sys.executable, str(REPO / "experiments" / "servo_chain.py"), "world=arm_rpr",
           "truth_model=false", "progress=false", f"hydra.run.dir={tmp_path}"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = json.loads((tmp_path / "metrics.json").read_text())
    st = m["structure"]
    for key in ("exact", "joint_types", "axis_angle_error_deg", "axis_line_distance_m", "ari"):
        assert key in st
    assert st["joint_types"] == ["revolute", "prismatic", "revolute"]
    assert len(st["axis_angle_error_deg"]) == 3 and 0.0 <= st["ari"] <= 1.0
    assert {"identification", "servo", "oracle_servo"} <= set(m) and "truth_model_servo" not in m
    sv = m["servo"]
    assert sv["status"] in ("converged", "max_steps") or sv["status"].startswith(("lost", "err"))
    assert len(sv["err_t_mm"]) == 3 and isinstance(sv["strict"], bool)
    assert m["oracle_servo"]["converged"] and m["oracle_servo"]["strict"]
    for name in ("tree.png", "run.rrd", "steps.csv"):
        assert (tmp_path / name).stat().st_size > 0, name
    header = (tmp_path / "steps.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "step" and "q_0" in header and "u_2" in header
