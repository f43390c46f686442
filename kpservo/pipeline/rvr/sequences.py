"""RVR sequences as recording folders: record one (``record_sequence_folder``), load one
(``load_sequence``), and make the twin's set (``make_sim_sequences``).

The twin's sequence maker stays here rather than in ``kpservo.sim``: it drives the pipeline's
excitation (``ExcitationConfig``) through the pipeline's recorder, and sim sits below pipeline.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from kpservo.pipeline.identification import record_excitation
from kpservo.pipeline.rvr.excitation import KINDS, ExcitationConfig
from kpservo.rgbd import RGBDFrame


def load_sequence(path: str | Path) -> tuple[list[RGBDFrame], np.ndarray, dict]:
    """A recording folder -> (frames I_0..I_T, commands (T, 2), manifest meta).

    The commands are the recorded ``apply`` lines; a recording of a sequence holds one command
    between consecutive frames (I_0 first), so T = frames − 1 is checked. A recording made with
    ``still_frames`` K > 1 (its meta says so) starts with K frames of the still body: I_0 is
    their ``average_still_frames``, as when it was recorded.
    """
    from kpservo.hardware.replay import RecordingError, ReplaySource
    from kpservo.pipeline.identification import average_still_frames

    src = ReplaySource(path)
    frames = [src.frame(i) for i in range(len(src))]
    k_still = int(src.manifest.get("meta", {}).get("still_frames", 1))
    if k_still > 1:
        if len(frames) < k_still:
            raise RecordingError(f"{path}: {len(frames)} frames, fewer than {k_still} still ones")
        frames = [average_still_frames(frames[:k_still])] + frames[k_still:]
    cmds = [c["u"] for c in src.commands if c.get("kind", "apply") == "apply"]
    commands = np.asarray(cmds, np.float64).reshape(-1, 2)
    if len(frames) < 2:
        raise RecordingError(f"{path}: a sequence needs at least 2 frames, has {len(frames)}")
    if commands.shape[0] != len(frames) - 1:
        # A killed run may hold a command whose frame never landed: keep the ones that have one.
        if commands.shape[0] == len(frames):
            commands = commands[:-1]
        else:
            raise RecordingError(
                f"{path}: {len(frames)} frames but {commands.shape[0]} commands (need frames − 1)"
            )
    return frames, commands, dict(src.manifest.get("meta", {}))


def record_sequence_folder(
    source,
    actuator,
    commands: np.ndarray,
    dt: float,
    path: str | Path,
    *,
    meta: dict | None = None,
    after_frame: Callable[[int], dict | None] | None = None,
    fsync: bool = True,
    still_frames: int = 1,
) -> list[RGBDFrame]:
    """Record an excitation (I_0, then apply + capture per command) into a recording folder.

    With ``still_frames`` K > 1 the K captures of the still body are all recorded (the meta
    says K, ``load_sequence`` averages them again) and I_0 is their mean depth.

    ``after_frame(k)`` may return per-frame extras (e.g. the twin's true pose) collected into
    the manifest's ``meta["per_frame"]``. The recording is closed (complete) on return and on
    any exception (``ended_by`` names it).
    """
    from kpservo.hardware.recording import Recorder, RecordingActuator, RecordingSource

    meta = dict(meta or {}, dt_s=float(dt), still_frames=int(still_frames))
    rec = Recorder(path, source.intrinsics, meta=meta, fsync=fsync)
    extras: list[dict] = []
    src = RecordingSource(source, rec)
    act = RecordingActuator(actuator, rec)

    def on_frame(frame, u):
        if after_frame is not None:
            e = after_frame(len(extras))
            extras.append(e or {})

    ended = None
    try:
        frames = record_excitation(
            src, act, commands, dt, still_frames=still_frames, on_frame=on_frame
        )
    except BaseException as e:
        ended = type(e).__name__
        raise
    finally:
        final = {"per_frame": extras} if after_frame is not None else {}
        if ended is not None:
            final["ended_by"] = ended
        rec.close(**final)
    return frames


# ---- simulated sequences on the twin ------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SimSequencesConfig:
    """The twin's sequences for ``source=sim``.

    Attributes:
        per_kind: sequences of each kind (paper: 5).
        seed: draws of start poses and noise streams.
        translation_steps, rotation_steps: T (paper: 16 and 36).
        linear_m_s, turns: see ExcitationConfig.
        heading_spread_deg: start headings of translation sequences drawn within ±this.
        position_spread_m: start positions drawn within ±this of the centred start.
        velocity_noise_rel: the twin's multiplicative command noise.
        width, height: image size, pixels.
    """

    per_kind: int = 5
    seed: int = 0
    translation_steps: int = 16
    rotation_steps: int = 36
    linear_m_s: float = 0.3
    turns: float = 1.05
    heading_spread_deg: float = 15.0
    position_spread_m: float = 0.05
    velocity_noise_rel: float = 0.02
    width: int = 640
    height: int = 400


def make_sim_sequences(out_dir: str | Path, cfg: SimSequencesConfig | None = None) -> list[Path]:
    """Record ``per_kind`` translation and rotation sequences of the twin into
    ``out_dir/{translation,rotation}_NN`` (kpservo recordings; meta holds the true poses)."""
    from kpservo.sim.rvr import RVRTwin, RVRTwinConfig

    cfg = cfg or SimSequencesConfig()
    out_dir = Path(out_dir)
    rng = np.random.default_rng([int(cfg.seed), 0x5EC])
    twin_cfg = RVRTwinConfig(seed=cfg.seed, width=cfg.width, height=cfg.height,
                             velocity_noise_rel=cfg.velocity_noise_rel)  # fmt: skip
    paths = []
    with RVRTwin(twin_cfg) as twin:
        dt = twin_cfg.dt_s
        for kind in KINDS:
            exc = ExcitationConfig(
                kind=kind, dt_s=dt, linear_m_s=cfg.linear_m_s, turns=cfg.turns,
                steps=cfg.translation_steps if kind == "translation" else cfg.rotation_steps,
            )  # fmt: skip
            u = exc.commands()
            for i in range(cfg.per_kind):
                th = math.radians(rng.uniform(-1, 1) * cfg.heading_spread_deg)
                if kind == "rotation":
                    th = rng.uniform(-math.pi, math.pi)
                centre = rng.uniform(-1, 1, 2) * cfg.position_spread_m
                half = 0.5 * exc.num_steps * dt * cfg.linear_m_s if kind == "translation" else 0
                start = np.array([centre[0] - half * math.cos(th),
                                  centre[1] - half * math.sin(th), th])  # fmt: skip
                twin.reset(pose_2d=start, seed=int(rng.integers(1 << 31)))
                path = out_dir / f"{kind}_{i:02d}"
                meta = {"kind": kind, "source": "sim", "robot": "sim", "camera": "sim",
                        "mode": f"record-{kind}", "command": u[0].tolist(),
                        "sim_start_pose_2d": start.tolist()}  # fmt: skip
                record_sequence_folder(
                    twin,
                    twin,
                    u,
                    dt,
                    path,
                    meta=meta,
                    fsync=False,
                    after_frame=lambda k: {"pose_2d": twin.pose_2d.tolist()},
                )
                paths.append(path)
    return paths
