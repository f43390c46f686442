"""Candidate causes of the relative-pose app's accuracy gaps, each measured on every window.

    python scripts/study_relpose_candidates.py [--out results/relpose_candidates.json] [WINDOW ...]

Runs ours (``relpose.make_estimator``) and the plain baseline (``relpose.baseline_estimator``)
on each window (default: the four in ../shared/data) under one variant of the app's settings
at a time, and prints the medians and ours / baseline ratios. Features and matches are
computed once per window and image pair and shared by every variant (the matchers are
deterministic), and the registration is fitted once (``registration.mode=auto``) and passed
on as ``manual`` with the fitted values, so a variant costs only its fits. Nothing here is
tuned per window: every variant is one setting applied to all windows alike.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

from kpservo.pipeline import relpose as rp
from kpservo.pipeline.relpose.windows import SHARED_DATA

WINDOWS = (
    "redkitchen-300-349",
    "redkitchen-600-649",
    "redkitchen-900-949",
    "tum-fr1-rpy-000-019",
)


class CachedMatcher:
    """A matcher whose features (per image) and matches (per pair of feature sets) are
    computed once. Images are told apart by a hash of their pixels; with ``path`` set the
    cache is also kept on disk (pickled), so a later run skips the matcher altogether."""

    def __init__(self, inner, path: Path | None = None):
        self.inner = inner
        self.path = path
        self._features: dict[str, object] = {}
        self._matches: dict[tuple[str, str], object] = {}
        self._names: dict[int, str] = {}  # id(features) -> the image's hash
        self._dirty = False
        if path is not None and path.is_file():
            with path.open("rb") as f:
                self._features, self._matches = pickle.load(f)
            self._names = {id(v): k for k, v in self._features.items()}

    def detect(self, image: np.ndarray):
        key = hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest()
        if key not in self._features:
            self._features[key] = self.inner.detect(image)
            self._names[id(self._features[key])] = key
            self._dirty = True
        return self._features[key]

    def match_features(self, f0, f1):
        key = (self._names[id(f0)], self._names[id(f1)])
        if key not in self._matches:
            self._matches[key] = self.inner.match_features(f0, f1)
            self._dirty = True
        return self._matches[key]

    def save(self) -> None:
        if self.path is not None and self._dirty:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self.path.open("wb") as f:
                pickle.dump((self._features, self._matches), f)
            self._dirty = False


def variants() -> dict[str, dict]:
    """name -> the settings it changes from the app's defaults (dotted keys)."""
    return {
        "no lens (before)": {"lens": False},
        "lens (new default)": {},
        "(b) prior cap 0.3 %": {"reprojection.prior_sigma_rel": 0.003},
        "(b) prior cap 0.5 %": {"reprojection.prior_sigma_rel": 0.005},
        "(b) prior cap 1 %": {"reprojection.prior_sigma_rel": 0.01},
        "(b) prior cap 3 % (adaptive)": {"reprojection.prior_sigma_rel": 0.03},
        "(b) sigma_px 1.0": {"reprojection.sigma_px": 1.0},
        "(b) prior grows with shift, 100 px": {"reprojection.prior_shift_px": 100.0},
        "(b) prior grows with shift, 200 px": {"reprojection.prior_shift_px": 200.0},
        "(b) prior grows with shift, 50 px": {"reprojection.prior_shift_px": 50.0},
        "(b) sigma_px 0.7": {"reprojection.sigma_px": 0.7},
        "(b) sigma_px 1.0, shift 50 px": {
            "reprojection.sigma_px": 1.0,
            "reprojection.prior_shift_px": 50.0,
        },
        "(b) sigma_px 1.0, shift 100 px": {
            "reprojection.sigma_px": 1.0,
            "reprojection.prior_shift_px": 100.0,
        },
        "(c) registration none": {"registration.mode": "none"},
        "matcher sift": {"matcher.name": "sift"},
        "depth bilinear (straddle 3 %)": {"depth.method": "bilinear"},
        "depth median 5x5": {"depth.method": "median"},
        "cauchy 1 px": {"reprojection.cauchy_px": 1.0},
        "inlier 2 px": {"reprojection.inlier_px": 2.0},
        "(e) adapt 1x abs": {"reprojection.prior_adapt": 1.0},
        "(e) adapt 2x abs": {"reprojection.prior_adapt": 2.0},
        "(e) adapt 1x mad": {
            "reprojection.prior_adapt": 1.0,
            "reprojection.prior_adapt_center": "mad",
        },
        "(e) adapt 1x abs, probe 3 %": {
            "reprojection.prior_adapt": 1.0,
            "reprojection.prior_probe_rel": 0.03,
        },
        "(e) adapt 2x abs, probe 3 %": {
            "reprojection.prior_adapt": 2.0,
            "reprojection.prior_probe_rel": 0.03,
        },
        "(f) depth scale": {"reprojection.depth_model": "scale"},
        "(f) depth scale, probe 3 %": {
            "reprojection.depth_model": "scale",
            "reprojection.prior_probe_rel": 0.03,
        },
        "(f) depth scale + adapt 1x": {
            "reprojection.depth_model": "scale",
            "reprojection.prior_adapt": 1.0,
        },
        "(g) depth affine": {"reprojection.depth_model": "affine"},
        "(g) depth affine, probe 3 %": {
            "reprojection.depth_model": "affine",
            "reprojection.prior_probe_rel": 0.03,
        },
        "(g) depth affine + adapt 1x, probe 3 %": {
            "reprojection.depth_model": "affine",
            "reprojection.prior_adapt": 1.0,
            "reprojection.prior_probe_rel": 0.03,
        },
        "(d) mode direct": {"mode": "direct"},
        "(d) mode chain": {"mode": "chain"},
    }


def with_settings(cfg: rp.RelativePoseConf, changes: dict) -> rp.RelativePoseConf:
    """A copy of cfg with dotted keys set (one level of nesting)."""
    cfg = dataclasses.replace(cfg)
    for key, value in changes.items():
        if "." in key:
            group, name = key.split(".")
            setattr(cfg, group, dataclasses.replace(getattr(cfg, group), **{name: value}))
        else:
            setattr(cfg, key, value)
    return cfg


def medians(err: np.ndarray) -> dict:
    return {
        "rotation_deg": float(np.median(err[1:, 0])),
        "translation_cm": float(100 * np.median(err[1:, 1])),
    }


def study_window(folder_path: Path, names: list[str], cache: Path | None = None) -> dict:
    """All variants on one window -> {variant: {ours, baseline, ratio}}."""
    base_cfg = rp.RelativePoseConf(data_dir=str(folder_path))
    folder, frames, refs = rp.load_window(base_cfg)
    reg, info = rp.fit_registration(base_cfg, folder.intrinsics, frames)
    fitted = dataclasses.replace(
        base_cfg.registration,
        mode="manual",
        scale=reg.scale,
        du=reg.du,
        dv=reg.dv,
        bx=reg.bx,
        by=reg.by,
    )
    ours_matchers: dict[str, CachedMatcher] = {}  # one cache per matcher setting
    baseline_matcher = None
    baselines: dict[bool, dict] = {}
    out = {"registration": info}
    table = variants()
    for name in names:
        cfg = with_settings(base_cfg, table[name])
        if cfg.registration.mode == "auto":
            cfg.registration = fitted
        t0 = time.perf_counter()
        est, _ = rp.make_estimator(cfg, folder, frames)
        key = repr(cfg.matcher)
        if key not in ours_matchers:
            path = None if cache is None else cache / f"{folder_path.name}-{len(ours_matchers)}.pkl"
            ours_matchers[key] = CachedMatcher(est.matcher, path)
        est.matcher = ours_matchers[key]
        res = est.run(frames)
        ours = medians(rp.evaluate(res, refs))
        if cfg.lens not in baselines:
            base = rp.baseline_estimator(folder, cfg.lens)
            baseline_matcher = baseline_matcher or CachedMatcher(
                base.matcher, None if cache is None else cache / f"{folder_path.name}-base.pkl"
            )
            base.matcher = baseline_matcher
            baselines[cfg.lens] = medians(rp.evaluate(base.run(frames), refs))
        for m in [*ours_matchers.values(), baseline_matcher]:
            m.save()
        b = baselines[cfg.lens]
        ratio = {k: ours[k] / max(b[k], 1e-12) for k in ours}
        out[name] = {
            "ours": ours,
            "baseline": b,
            "ratio": ratio,
            "chained": int(sum(r["chained"] for r in res[1:])),
            "seconds": time.perf_counter() - t0,
        }
        print(
            f"{folder_path.name:22s} {name:30s} ours {ours['rotation_deg']:.3f} / "
            f"{ours['translation_cm']:.2f}  base {b['rotation_deg']:.3f} / "
            f"{b['translation_cm']:.2f}  ratio {ratio['rotation_deg']:.2f} / "
            f"{ratio['translation_cm']:.2f}",
            flush=True,
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("windows", nargs="*", default=list(WINDOWS))
    ap.add_argument("--out", type=Path, default=None, help="JSON of every figure")
    ap.add_argument("--cache", type=Path, default=None, help="keep features/matches here")
    ap.add_argument("--variants", nargs="*", default=None, help="names (default: all)")
    args = ap.parse_args(argv)
    names = args.variants or list(variants())
    unknown = [n for n in names if n not in variants()]
    if unknown:
        print(f"unknown variant(s): {unknown}", file=sys.stderr)
        return 2
    paths = [Path(w) if "/" in w else SHARED_DATA / w for w in args.windows]
    missing = [str(p) for p in paths if not p.is_dir()]
    if missing:
        print(f"folder(s) not found: {', '.join(missing)}", file=sys.stderr)
        return 2
    results = {p.name: study_window(p, names, args.cache) for p in paths}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
