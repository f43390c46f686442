"""The Hydra apps: bad configs fail at start-up; servo.py writes the documented outputs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _run(app: str, *overrides: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, HYDRA_FULL_ERROR="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    return subprocess.run(
        [sys.executable, str(REPO / "experiments" / app), *overrides],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO,
    )  # fmt: skip


def _compose(*overrides: str):
    from hydra import compose, initialize_config_dir

    from kpservo.pipeline import appconfig

    appconfig.register()
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base=None):
        return compose(config_name="servo", overrides=list(overrides))


def test_default_config_builds():
    from kpservo.pipeline import appconfig

    built = appconfig.build(_compose())
    assert built["servo"].controller.kp == pytest.approx(0.2)
    assert built["servo"].controller.kd == pytest.approx(0.3)
    assert built["ident"].tracker == "lk_anchored"
    assert built["explore"].steps == 120


@pytest.mark.parametrize(
    "override, message",
    [
        ("controller.kp=-0.2", "gains must be non-negative"),
        ("identify.max_seeds=2", "max_seeds"),
        ("world.dt_s=0", "dt_s"),
        ("world.fovy_deg=-5", "fovy_deg"),
        ("estimator.min_inliers=2", "min_inliers"),
        ("world.depth_noise_kind=pink", "kind must be"),
    ],
)
def test_impossible_values_are_refused(override, message):
    from kpservo.pipeline import appconfig

    with pytest.raises(ValueError, match=message):
        appconfig.build(_compose(override))


@pytest.mark.parametrize("override", ["controller.kpp=0.2", "controller.kp=fast"])
def test_typos_and_wrong_types_are_refused(override):
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException):
        _compose(override)


def test_app_exits_nonzero_on_bad_config(tmp_path):
    res = _run(
        "servo.py", "controller.kd=-1", f"hydra.run.dir={tmp_path}", "rerun=false", timeout=300
    )
    assert res.returncode != 0
    assert "gains must be non-negative" in res.stderr + res.stdout
    assert not (tmp_path / "metrics.json").exists()


@pytest.mark.slow
def test_servo_app_with_saved_identification(tshape_identification, tmp_path):
    _, ident, _, _ = tshape_identification
    path = ident.save(tmp_path / "ident.npz")
    out = tmp_path / "run"
    res = _run(
        "servo.py", "world.seed=3", f"identification={path}", f"hydra.run.dir={out}",
        "rerun=true", "progress=false",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["identification"]["dims"] == {"translation": 2, "rotation": 1}
    for stage in ("servo", "gt_servo"):
        assert isinstance(m[stage]["converged"], bool)
        assert m[stage]["steps"] >= 1
        assert m[stage]["final_true_error"]["top_face_rms_m"] >= 0
        assert m[stage]["final_true_error"]["rotation_deg"] >= 0
    assert m["servo"]["converged"] and m["servo"]["final_true_error"]["top_face_rms_m"] < 5e-3
    assert len(m["identification"]["singular_values"]["translation_m"]) == 3
    assert len(m["identification"]["M"]) == 3
    for name in ("steps.csv", "fig5_servo_error.png", "fig7_singular_values.png", "run.rrd"):
        assert (out / name).stat().st_size > 0, name
