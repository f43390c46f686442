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


def test_model_code_is_imported_from_a_torch_hub_clone(tmp_path, monkeypatch):
    """A clone in the torch-hub cache is imported as the package ``cotracker`` (its absolute
    ``cotracker.*`` imports resolve inside it) and the import path is left as it was."""
    import sys

    from kpservo.vision.trackers import cotracker as module

    if "cotracker" in sys.modules:
        pytest.skip("a cotracker package is already imported in this process")
    package = tmp_path / "facebookresearch_co-tracker_main" / "cotracker"
    (package / "models").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "models" / "__init__.py").write_text("NAME = 'from the clone'\n")
    (package / "predictor.py").write_text("from cotracker.models import NAME\n")
    monkeypatch.setattr(module, "_hub_dir", lambda: tmp_path)
    path_before = list(sys.path)
    try:
        predictor = import_cotracker()
        assert predictor.NAME == "from the clone"
        assert predictor.__file__ == str(package / "predictor.py")
        assert sys.path == path_before
    finally:
        for name in [n for n in sys.modules if n == "cotracker" or n.startswith("cotracker.")]:
            del sys.modules[name]
