"""CoTracker3 adapter (Karaev et al., 2024), offline model, weights from local files only.

Neither CoTracker's model code nor its weights ship with a PyPI package, and nothing may be
downloaded at run time. The adapter looks for

- the model code: an importable ``cotracker`` package (``pip install`` of a local clone of
  facebookresearch/co-tracker), else the torch-hub clone ``<hub>/facebookresearch_co-tracker_*``;
- the weights: ``checkpoint`` if given, else ``$KPSERVO_COTRACKER_CKPT``, else the torch-hub
  cache ``<hub>/checkpoints/scaled_offline.pth`` (where ``torch.hub.load`` would have put them),

and raises :class:`CoTrackerUnavailable` naming what is missing and where it looked.
"""

from __future__ import annotations

import glob
import importlib
import importlib.util
import os
import sys
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from kpservo.vision.trackers.protocol import Tracks, check_points

CHECKPOINT_NAME = "scaled_offline.pth"  # CoTracker3 offline, the hub's cotracker3_offline
ENV_CHECKPOINT = "KPSERVO_COTRACKER_CKPT"


class CoTrackerUnavailable(RuntimeError):
    """CoTracker's code or weights are not on this machine."""


def _hub_dir() -> Path:
    import torch

    return Path(torch.hub.get_dir())


def find_checkpoint(checkpoint: str | Path | None = None) -> Path:
    """Resolve the CoTracker3 checkpoint path or raise CoTrackerUnavailable."""
    tried = []
    candidates = []
    if checkpoint is not None:
        candidates.append(Path(checkpoint))
    elif os.environ.get(ENV_CHECKPOINT):
        candidates.append(Path(os.environ[ENV_CHECKPOINT]))
    else:
        candidates.append(_hub_dir() / "checkpoints" / CHECKPOINT_NAME)
    for c in candidates:
        tried.append(str(c))
        if c.is_file():
            return c
    raise CoTrackerUnavailable(
        "CoTracker3 weights are missing (they cannot be downloaded here). Looked at: "
        + ", ".join(tried)
        + f". Put {CHECKPOINT_NAME} (facebook/cotracker3 on Hugging Face) there, or pass "
        f"checkpoint=... / set ${ENV_CHECKPOINT}."
    )


def _import_from_clone(package: Path):
    """``cotracker.predictor`` from the package folder of a clone, import path untouched:
    the package is registered under its own name, so its absolute ``cotracker.*`` imports
    resolve inside the clone."""
    spec = importlib.util.spec_from_file_location(
        "cotracker", package / "__init__.py", submodule_search_locations=[str(package)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules["cotracker"] = module
    try:
        spec.loader.exec_module(module)
        return importlib.import_module("cotracker.predictor")
    except BaseException:
        for name in [n for n in sys.modules if n == "cotracker" or n.startswith("cotracker.")]:
            del sys.modules[name]
        raise


def import_cotracker():
    """Import ``cotracker.predictor`` from an installed package or the torch-hub clone."""
    try:
        from cotracker import predictor  # type: ignore[import-not-found]

        return predictor
    except ImportError:
        pass
    clones = sorted(glob.glob(str(_hub_dir() / "facebookresearch_co-tracker_*")))
    for clone in clones:
        package = Path(clone) / "cotracker"
        if (package / "predictor.py").is_file() and (package / "__init__.py").is_file():
            return _import_from_clone(package)
    raise CoTrackerUnavailable(
        "CoTracker's model code is missing: no importable 'cotracker' package and no torch-hub "
        f"clone under {_hub_dir()}. Install a local clone of facebookresearch/co-tracker "
        "(pip install -e <clone>)."
    )


class CoTracker3Tracker:
    """CoTracker3 (offline model) behind the Tracker protocol.

    ``track`` runs the model once on the whole sequence with queries at frame 0 (its intended
    use: joint tracking over long windows). ``reset``/``step`` keep a sliding window of the last
    ``window`` frames and re-run the model on it each step, querying the window's first frame
    at the positions tracked there (a new frame costs one model pass over the window).

    Args:
        checkpoint: path to ``scaled_offline.pth``; None = env var, then the torch-hub cache.
        device: torch device; None = CUDA when available.
        window: frames kept for ``step``. (Visibility is the predictor's own thresholded
            output.)
    """

    name = "cotracker3"

    def __init__(
        self, checkpoint: str | Path | None = None, device: str | None = None, window: int = 16
    ) -> None:
        import torch

        self._torch = torch
        ckpt = find_checkpoint(checkpoint)
        predictor = import_cotracker()
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.model = predictor.CoTrackerPredictor(
            checkpoint=str(ckpt), offline=True, v2=False, window_len=60
        ).to(self.device)
        self.window = int(window)
        self._frames: list[np.ndarray] = []
        self._uv0: np.ndarray | None = None
        self._vis0: np.ndarray | None = None

    def _run(self, frames: list[np.ndarray], uv0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        torch = self._torch
        video = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)[None].float()
        q = np.concatenate([np.zeros((uv0.shape[0], 1), np.float32), uv0], axis=1)
        queries = torch.from_numpy(q)[None]
        with torch.no_grad():
            tracks, vis = self.model(video.to(self.device), queries=queries.to(self.device))
        return tracks[0].cpu().numpy().astype(np.float32), vis[0].cpu().numpy().astype(bool)

    def track(self, images: Iterable[np.ndarray], uv0: np.ndarray) -> Tracks:
        frames = [np.asarray(im) for im in images]
        if not frames:
            raise ValueError("track needs at least one image")
        uv0 = check_points(uv0)
        if uv0.shape[0] == 0:
            t = len(frames)
            return Tracks(np.zeros((t, 0, 2), np.float32), np.zeros((t, 0), bool))
        uv, vis = self._run(frames, uv0)
        # Lost stays lost, and a lost point keeps its last visible position (protocol).
        vis = np.logical_and.accumulate(vis, axis=0)
        for k in range(1, uv.shape[0]):
            uv[k] = np.where(vis[k][:, None], uv[k], uv[k - 1])
        return Tracks(uv, vis)

    def reset(self, image: np.ndarray, uv: np.ndarray) -> None:
        self._frames = [np.asarray(image)]
        self._uv_hist = [check_points(uv)]
        self._vis_hist = [np.ones(len(uv), bool)]

    def step(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not self._frames:
            raise RuntimeError("CoTracker3Tracker.step called before reset")
        self._frames.append(np.asarray(image))
        if len(self._frames) > self.window:
            self._frames.pop(0)
            self._uv_hist.pop(0)
            self._vis_hist.pop(0)
        uv_start, vis_start = self._uv_hist[0], self._vis_hist[0]
        uv, vis = self._run(self._frames, uv_start)
        prev_uv, prev_vis = self._uv_hist[-1], self._vis_hist[-1]
        v = vis[-1] & vis_start & prev_vis
        out = np.where(v[:, None], uv[-1], prev_uv).astype(np.float32)
        self._uv_hist.append(out)
        self._vis_hist.append(v)
        return out.copy(), v.copy()
