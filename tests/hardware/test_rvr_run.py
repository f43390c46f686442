"""scripts/rvr_run.py end to end on the twin (subprocesses, small T) and its error paths."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "rvr_run.py"


def run(args, tmp_path, *, stdin=subprocess.DEVNULL, timeout=300):
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONWARNINGS="ignore")
    cmd = [sys.executable, str(SCRIPT), *args, "--out", str(tmp_path), "--fast-recording"]
    return subprocess.run(cmd, cwd=REPO, env=env, stdin=stdin, capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip


def result(tmp_path, name) -> dict:
    return json.loads((tmp_path / name / "result.json").read_text())


def manifest(path: Path) -> dict:
    return json.loads((path / "manifest.json").read_text())


def commands(path: Path) -> list[dict]:
    return [json.loads(x) for x in (path / "commands.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_record_identify_servo_on_the_twin(tmp_path):
    """record-translation (T = 8) -> identify from the replay -> servo 10 cm further."""
    p = run(["record-translation", "--name", "rec", "--steps", "8"], tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    r = result(tmp_path, "rec")
    rec = Path(r["recording"])
    m = manifest(rec)
    # I_0 from the K still frames (all recorded), then one frame a command
    k_still = m["meta"]["still_frames"]
    assert k_still == 30
    assert m["complete"] and m["num_frames"] == 9 + k_still - 1
    assert m["meta"]["kind"] == "translation"
    cmds = commands(rec)
    assert [c["kind"] for c in cmds] == ["apply"] * 8 + ["stop"]
    assert r["sim_travel_m"] == pytest.approx(8 * 0.1 * 0.3 * 0.97, rel=0.05)

    p = run(["identify", "--camera", f"replay:{rec}", "--name", "ident"], tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    info = json.loads((tmp_path / "ident" / "identification.json").read_text())
    assert info["kind"] == "translation" and info["dims"]["d_t"] == 1
    assert info["axis"]["dof"] == "translation" and info["sigma_ratio_t"] > 10
    assert abs(info["axis"]["gain"]) == pytest.approx(0.97, rel=0.05)
    assert not (tmp_path / "ident" / "recording").exists()  # nothing new was captured

    npz = tmp_path / "ident" / "identification.npz"
    cfg = tmp_path / "settings.yaml"
    cfg.write_text("controller:\n  kd: 0.25\nestimator:\n  threshold_m: 0.025\n")
    p = run(["servo", "--ident", str(npz), "--goal", "0.1", "--relative", "--name", "servo",
             "--config", str(cfg), "--set", "controller.kp=0.3"], tmp_path)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    r = result(tmp_path, "servo")
    assert r["converged"] and r["dof"] == "translation"
    # The settings reached the servo (and are recorded with the run), the rest stay defaults:
    # the estimator's are its real-time preset's.
    from kpservo.pipeline.estimate import REALTIME_ESTIMATOR

    assert (r["controller"]["kp"], r["controller"]["kd"]) == (0.3, 0.25)
    assert r["estimator"]["threshold_m"] == 0.025
    assert r["estimator"]["num_hypotheses"] == REALTIME_ESTIMATOR.num_hypotheses == 64
    assert r["estimator"]["refine_iterations"] == REALTIME_ESTIMATOR.refine_iterations
    assert r["controller"]["max_angular_rad_s"] <= r["safety_caps"]["max_angular_rad_s"]
    assert r["goal"] - r["start"] == pytest.approx(0.1)
    assert abs(r["true_error"]) < 0.02
    m = manifest(Path(r["recording"]))
    assert m["complete"] and m["num_frames"] == r["steps"] + 1
    assert commands(Path(r["recording"]))[-1]["kind"] == "stop"


def test_estop_key_stops_the_robot_and_closes_the_recording(tmp_path):
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONWARNINGS="ignore")
    cmd = [sys.executable, str(SCRIPT), "record-rotation", "--steps", "400", "--turns", "8",
           "--name", "es", "--out", str(tmp_path), "--fast-recording"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        rec = tmp_path / "es" / "recording"
        t0 = time.monotonic()
        while not (rec / "frames.jsonl").is_file() or manifest_frames(rec) < 3:
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            assert time.monotonic() - t0 < 120
            time.sleep(0.2)
        proc.stdin.write("q")
        proc.stdin.flush()
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 3, err[-2000:]
    r = result(tmp_path, "es")
    assert r["status"] == "stopped" and "e-stop" in r["reason"]
    m = manifest(rec)
    assert m["complete"] and m["meta"]["ended_by"] == "SafetyStop"
    assert 3 <= m["num_frames"] < 401
    assert commands(rec)[-1]["kind"] == "stop"


def manifest_frames(rec: Path) -> int:
    try:
        return manifest(rec)["num_frames"]
    except (OSError, json.JSONDecodeError, KeyError):
        return 0


def test_workspace_and_duration_limits(tmp_path):
    # 60 steps at 0.4 m/s would drive 2.3 m: the robot leaves the view and is stopped.
    p = run(["record-translation", "--steps", "60", "--speed", "0.4", "--name", "ws",
             "--sim-start=-0.2,0,0"], tmp_path)  # fmt: skip
    assert p.returncode == 3, p.stderr[-2000:]
    r = result(tmp_path, "ws")
    assert "workspace" in r["reason"] and "left the camera view" in r["reason"]
    assert manifest(tmp_path / "ws" / "recording")["complete"]
    # Simulated time limit: 1 s of a 36-step (3.6 s) turn.
    p = run(["record-rotation", "--max-duration", "1.0", "--name", "dur"], tmp_path)
    assert p.returncode == 3
    r = result(tmp_path, "dur")
    assert "duration" in r["reason"]
    m = manifest(tmp_path / "dur" / "recording")
    # the K still frames before the excitation are recorded too (I_0 is their mean)
    assert 10 <= m["num_frames"] - (m["meta"]["still_frames"] - 1) <= 13


def test_velocity_caps_clip_the_commands(tmp_path):
    p = run(["record-translation", "--steps", "4", "--speed", "0.5", "--max-linear", "0.2",
             "--name", "cap"], tmp_path)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    r = result(tmp_path, "cap")
    # the recorded commands are the requested ones; the twin moved at the cap
    assert r["sim_travel_m"] == pytest.approx(4 * 0.1 * 0.2 * 0.97, rel=0.05)


@pytest.mark.parametrize(
    "args, message",
    [
        (["record-translation", "--robot", "rvr", "--camera", "sim"], "needs --robot sim"),
        (["record-translation", "--camera", "oakd"], "no OAK-D sees"),
        (["record-rotation", "--camera", "replay:/nonexistent"], "needs a live camera"),
        (["servo", "--goal", "0.1"], "needs --ident"),
        (["servo", "--ident", "/nonexistent.npz", "--goal", "1"], "no such file"),
        (["identify"], "needs --kind"),
        (["identify", "--camera", "webcam"], "--camera must be"),
        (["record-translation", "--sim-start", "1,2"], "x,y,deg"),
        (["record-translation", "--set", "controller.kpp=1"], "unknown setting(s) ['kpp']"),
        (["record-translation", "--set", "controller.kp=fast"], "controller.kp must be"),
        (["record-translation", "--set", "estimator.threshold_m=-1"], "threshold_m"),
        (["record-translation", "--set", "kp=0.3"], "SECTION.KEY=VALUE"),
        (
            ["record-translation", "--set", "controller.max_angular_rad_s=2.5"],
            "exceeds the safety cap 2.0",
        ),
        (
            ["record-translation", "--robot", "rvr", "--camera", "oakd", "--max-angular", "3"],
            "exceeds the robot's limit 2.0",
        ),
        (["record-translation", "--config", "/nonexistent.yaml"], "no such file"),
    ],
)
def test_bad_arguments_exit_2_without_touching_a_device(tmp_path, args, message):
    p = run(args, tmp_path, timeout=60)
    assert p.returncode == 2
    assert message in p.stderr
    assert not any(tmp_path.iterdir())  # no run folder, no recording


def test_lowered_cap_lowers_the_servo_limit_with_a_note(tmp_path):
    """A safety cap below the servo's default command limit: the servo uses the cap, says so."""
    spec = importlib.util.spec_from_file_location("rvr_run", SCRIPT)
    rvr_run = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rvr_run)
    from kpservo.pipeline.rvr.run import servo_config

    a = rvr_run.parse_args(["servo", "--max-linear", "0.2"])
    with pytest.warns(RuntimeWarning, match="lowered from its default 0.4 to the safety cap 0.2"):
        cfg, notes = servo_config(a)
    assert cfg.max_linear_m_s == 0.2 and cfg.max_angular_rad_s == 1.5 and len(notes) == 1


def test_device_and_recording_errors_exit_4(tmp_path):
    p = run(["identify", "--camera", f"replay:{tmp_path / 'missing'}", "--name", "rep"], tmp_path)
    assert p.returncode == 4
    r = result(tmp_path, "rep")
    assert r["status"] == "error" and "not a recording folder" in r["reason"]
    p = run(["record-translation", "--robot", "rvr", "--camera", "oakd", "--port",
             "/dev/null-rvr", "--name", "dev"], tmp_path)  # fmt: skip
    assert p.returncode == 4
    r = result(tmp_path, "dev")
    # the camera opens first (depthai is not installed here), so the robot is never woken
    assert "OakDError" in r["reason"] or "RVRError" in r["reason"]
