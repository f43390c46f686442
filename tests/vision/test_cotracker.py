"""CoTracker3 adapter: clear failure without weights; real tracking only where they exist."""

from __future__ import annotations

import numpy as np
import pytest
from vision_synth import affine, apply, texture, warp

from kpservo.vision.trackers.cotracker import (
    CoTracker3Tracker,
    CoTrackerUnavailable,
    find_checkpoint,
    import_cotracker,
)


def test_missing_weights_are_reported_with_the_paths(tmp_path):
    missing = tmp_path / "scaled_offline.pth"
    with pytest.raises(CoTrackerUnavailable, match="weights are missing") as e:
        find_checkpoint(missing)
    assert str(missing) in str(e.value)
    with pytest.raises(CoTrackerUnavailable):
        CoTracker3Tracker(checkpoint=missing)


def _available():
    try:
        find_checkpoint()
        import_cotracker()
    except CoTrackerUnavailable as e:
        return str(e)
    return None


@pytest.mark.slow
def test_cotracker_follows_a_translation():
    why = _available()
    if why is not None:
        pytest.skip(why)
    tex = texture(seed=9)
    As = [affine(0.0, (0, 0), shift=(2.0 * k, 1.0 * k)) for k in range(8)]
    frames = [warp(tex, A) for A in As]
    uv0 = np.array([[100.0, 100.0], [200.0, 120.0], [150.0, 60.0]], np.float32)
    tr = CoTracker3Tracker().track(frames, uv0)
    err = np.linalg.norm(tr.uv[-1] - apply(As[-1], uv0), axis=1)
    assert tr.visible[-1].all() and np.median(err) < 1.0
