"""Rerun logging of identification and servo runs into a ``.rrd`` file.

Entity layout: ``camera`` (pinhole, OpenCV axes) with ``camera/rgb``, ``camera/depth``,
``camera/rgb/keypoints``; ``world/points`` (3-D keypoints); ``world/body`` (the estimated pose
relative to I_0); scalar series under ``q/<i>`` and ``q_goal/<i>``. Timelines: ``stage`` step
counters ``ident_step`` and ``servo_step``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from kpservo.rgbd import RGBDFrame, depth_to_mm


class RerunLogger:
    """Writes one recording to ``path`` (no viewer is spawned).

    Args:
        path: the ``.rrd`` file.
        app_id: rerun application id.
        image_every: log images every this many steps (images dominate the file size).
    """

    def __init__(self, path: str | Path, app_id: str = "kpservo", image_every: int = 1) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(app_id)
        self.rec.save(str(self.path))
        self.image_every = max(1, int(image_every))
        self._camera_logged = False

    def _camera(self, frame: RGBDFrame) -> None:
        if self._camera_logged:
            return
        intr = frame.intrinsics
        self.rec.log(
            "camera",
            rr.Pinhole(
                focal_length=[intr.fx, intr.fy],
                principal_point=[intr.cx, intr.cy],
                resolution=[intr.width, intr.height],
                camera_xyz=rr.ViewCoordinates.RDF,
            ),
            static=True,
        )
        self._camera_logged = True

    def frame(
        self,
        timeline: str,
        step: int,
        frame: RGBDFrame,
        *,
        uv: np.ndarray | None = None,
        points: np.ndarray | None = None,
        R: np.ndarray | None = None,
        t: np.ndarray | None = None,
        q: np.ndarray | None = None,
        q_goal: np.ndarray | None = None,
    ) -> None:
        """Log one step: images (every ``image_every``), keypoints, 3-D points, pose, q."""
        self._camera(frame)
        self.rec.set_time(timeline, sequence=int(step))
        if step % self.image_every == 0:
            # JPEG for colour and millimetre uint16 for depth keep a 400-frame run ~20 MB.
            self.rec.log("camera/rgb", rr.Image(frame.rgb).compress(jpeg_quality=85))
            if step % (5 * self.image_every) == 0:
                depth_mm = depth_to_mm(frame.depth)
                self.rec.log("camera/depth", rr.DepthImage(depth_mm, meter=1000.0))
        if uv is not None and len(uv):
            self.rec.log("camera/rgb/keypoints", rr.Points2D(np.asarray(uv), radii=2.0))
        if points is not None and len(points):
            self.rec.log("world/points", rr.Points3D(np.asarray(points), radii=0.002))
        if R is not None and t is not None:
            self.rec.log(
                "world/body", rr.Transform3D(translation=np.asarray(t), mat3x3=np.asarray(R))
            )
        if q is not None:
            for i, v in enumerate(np.asarray(q)):
                self.rec.log(f"q/{i}", rr.Scalars(float(v)))
        if q_goal is not None:
            for i, v in enumerate(np.asarray(q_goal)):
                self.rec.log(f"q_goal/{i}", rr.Scalars(float(v)))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
