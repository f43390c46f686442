"""The one servo loop's fault semantics on scripted fakes (no rendering, no tracker).

A fake policy drives a scalar towards 0 and "measures" it from a script of per-step outcomes,
so every branch of ``ServoLoop.run`` is reached in milliseconds: exact zero on an untrusted
step, resume with a controller restart, the lost ending, the abort ending, the innovation gate,
the two ``done`` orders, and the ground-truth path without a camera.
"""

from __future__ import annotations

import numpy as np
import pytest

from kpservo.pipeline.loop import InnovationGate, ServoLoop
from kpservo.rgbd import Intrinsics, RGBDFrame, SourceTimeout

K = Intrinsics(50.0, 50.0, 7.5, 5.5, 16, 12)


class Clocked:
    """Source and actuator in one: every apply advances the clock, capture stamps it."""

    def __init__(self, drops=(), fail_apply_at=None) -> None:
        self.t, self.applies, self.captures = 0.0, [], 0
        self.stops, self.drops, self.fail_apply_at = 0, set(drops), fail_apply_at
        self.intrinsics, self.num_inputs = K, 1

    def apply(self, u, dt) -> None:
        if self.fail_apply_at == len(self.applies) + 1:
            raise OSError("link lost")
        self.applies.append(np.array(u, float))
        self.t += dt

    def stop(self) -> None:
        self.stops += 1

    def capture(self) -> RGBDFrame:
        i, self.captures = self.captures, self.captures + 1
        if i in self.drops:
            raise SourceTimeout(f"frame {i} dropped")
        z = np.ones((12, 16), np.float32)
        return RGBDFrame(np.zeros((12, 16, 3), np.uint8), z, K, timestamp=self.t)

    def close(self) -> None:
        pass


class Scripted:
    """x ← x + u per step; ``bad`` steps (1-based, over the whole run) measure nothing."""

    num_inputs = 1

    def __init__(self, x0=1.0, bad=(), jump_at=None, done_first=False, done_below=0.05):
        self.x, self.x_new, self.pred, self.bad, self.jump_at = x0, x0, x0, set(bad), jump_at
        self.done_first, self.done_below = done_first, done_below
        self.true_x, self.k, self.restarts, self.reacquired = x0, 0, 0, 0

    def command(self):
        return np.array([-0.5 * self.x]), abs(self.x) < self.done_below

    def predict(self, u, dt):
        self.true_x += float(u[0])  # the world moves...
        self.pred += float(u[0])  # ...and the policy predicts where

    def track(self, frame):
        self.k += 1
        if self.k in self.bad:
            return "pose not ok", None
        self.x_new = self.true_x + (1.0 if self.k == self.jump_at else 0.0)
        return None, None

    def innovation(self):
        d = np.zeros(6)
        d[0] = self.x_new - self.pred
        return d

    def reacquire(self, frame):
        if self.k in self.bad:
            return False
        self.x_new, self.reacquired = self.true_x, self.reacquired + 1
        return True

    def accept(self):
        self.x = self.pred = self.x_new

    def restart(self):
        self.restarts += 1

    def row(self, tracked):
        return {"x": self.x}


def run(policy, dev, *, max_lost=50, gate=None, max_steps=40, source=True):
    loop = ServoLoop(dev if source else None, dev, 0.1, max_lost=max_lost, gate=gate,
                     clock=lambda: dev.t, log_keys=("x",))  # fmt: skip
    status, k = loop.serve(lambda f: True, lambda: loop.run(policy, max_steps))
    return loop.result(status, k, 1.0, 0.0, policy.x)


def test_untrusted_steps_command_exact_zero_then_resume_with_a_restart():
    dev, pol = Clocked(), Scripted(bad=(3, 4))
    res = run(pol, dev)
    assert res.status == "converged" and res.converged
    held = res.log["held"].astype(bool)
    assert held.tolist()[:6] == [False, False, False, True, True, False]  # zero from step 4 on
    assert np.all(res.log["u"][held] == 0.0) and np.all(res.log["u"][~held] != 0.0)
    assert pol.restarts == 1 and dev.stops >= 3  # one stop per untrusted step, one at the end
    assert (3, "pose not ok") in res.events and (5, "resumed after 2 held steps") in res.events


def test_start_frame_timeouts_are_waited_out_and_missed_frames_are_held():
    dev = Clocked(drops=(0, 1, 5))  # two at the start, one mid-run (capture 5 = step 3)
    res = run(Scripted(), dev)
    assert res.converged and dev.captures > 3
    assert res.events[0][0] == 3 and res.events[0][1].startswith("no frame")


def test_lost_after_max_lost_untrusted_steps_with_the_robot_stopped():
    dev = Clocked()
    res = run(Scripted(bad=range(2, 100)), dev, max_lost=4)
    assert res.status.startswith("lost: pose untrustworthy for 5 steps (last: pose not ok)")
    assert res.steps == 1 + 5 and not res.converged
    assert np.all(res.log["u"][2:] == 0.0) and dev.stops >= 6


def test_a_failing_actuator_aborts_and_stops():
    dev = Clocked(fail_apply_at=3)
    res = run(Scripted(), dev)
    assert res.status == "aborted: actuator failed: OSError: link lost"
    assert res.steps == 3 and len(res.log["u"]) == 2 and dev.stops == 1
    assert res.events == [(3, res.status)]


def test_ctrl_c_stops_the_robot_and_propagates():
    class Interrupting(Clocked):
        def apply(self, u, dt):
            raise KeyboardInterrupt

    dev = Interrupting()
    with pytest.raises(KeyboardInterrupt):
        run(Scripted(), dev)
    assert dev.stops == 1


def test_the_innovation_gate_rejects_a_jump_and_re_identifies():
    gate = InnovationGate(max_t_m=0.2)
    pol = Scripted(jump_at=3)
    res = run(pol, Clocked(), gate=gate)
    assert res.converged and pol.reacquired == 1
    assert (3, "innovation 1000 mm: re-acquired") in res.events
    assert gate(np.full(6, np.nan)) == "non-finite pose"
    assert (
        InnovationGate(max_r_deg=5.0)(np.r_[0, 0, 0, 0, 0, np.radians(6)]) == "innovation 6.0 deg"
    )


@pytest.mark.parametrize("done_first", [False, True])
def test_done_order(done_first):
    """done_first ends before applying the done command; else after the next tracked step."""
    dev = Clocked()
    res = run(Scripted(done_first=done_first), dev)
    n_done = next(i for i, x in enumerate(res.log["x"]) if abs(x) < 0.05) + 1  # row of done
    assert res.converged
    assert len(dev.applies) == (n_done if done_first else n_done + 1)
    assert res.steps == len(dev.applies) + (1 if done_first else 0)


def test_a_policy_without_a_camera_runs_on_the_actuator_alone():
    dev = Clocked()
    res = run(Scripted(), dev, source=False)
    assert res.converged and dev.captures == 0 and not res.log["held"].any()
