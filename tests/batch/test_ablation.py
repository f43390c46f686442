"""Ablation sweeps (kpservo.batch.ablation, experiments/ablate.py): config schema, cells,
profiles, statistics, aggregation and plots; the smoke ablation end to end (slow)."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binomtest

from kpservo.batch import ablation
from kpservo.sim.observe import TrackerProfile

ROOT = Path(__file__).resolve().parents[2]
CONF = ROOT / "conf"
PROFILES = CONF / "profile"


def compose(overrides=(), hydra_node=False):
    from hydra import compose as h_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    ablation.register_configs()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return h_compose(
            config_name="ablate", overrides=list(overrides), return_hydra_config=hydra_node
        )


def to_conf(cfg) -> ablation.AblateConf:
    from omegaconf import OmegaConf

    return OmegaConf.to_object(cfg)


@pytest.mark.parametrize("k,n", [(0, 10), (3, 10), (10, 10), (17, 64), (250, 256)])
def test_wilson_interval_matches_scipy(k, n):
    ref = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    lo, hi = ablation.wilson_interval(k, n)
    assert lo == pytest.approx(ref.low, abs=1e-9)
    assert hi == pytest.approx(ref.high, abs=1e-9)


def test_ablation_configs_compose_and_paper_is_paper_scale():
    smoke = to_conf(compose(["ablation=smoke"]))
    assert smoke.name == "smoke" and len(ablation.expand_cells(smoke)) >= 3
    p = to_conf(compose(["ablation=paper"]))
    cells = ablation.expand_cells(p)
    hyd = compose(["ablation=paper"], hydra_node=True).hydra
    # One job: every axis, the four profiles included, is traced (one compiled program).
    assert not str(hyd.mode).endswith("MULTIRUN")
    profiles = sorted({c["profile"] for c in cells})
    assert len(profiles) == 4 and len(cells) == 4 * 5 * 3
    assert len({c["pixel_sigma_px"] for c in cells}) == 5
    assert len({c["gains"] for c in cells}) == 3
    assert p.worlds == 256
    for name in profiles + ["lk"]:
        ablation.load_profile(name, PROFILES)  # every profile the sweep names exists and loads
    for f in sorted((CONF / "ablation").glob("*.yaml")):
        ablation.expand_cells(to_conf(compose([f"ablation={f.stem}"])))


@pytest.mark.parametrize(
    "override",
    ["cell.pixel_sigma_pxx=1.0", "worlds=many", "vmap.gain=[paper]", "engine.num_keypoint=3"],
)
def test_typos_and_wrong_types_fail_at_start_up(override):
    from hydra.errors import ConfigCompositionException
    from omegaconf.errors import OmegaConfBaseException

    with pytest.raises((ConfigCompositionException, OmegaConfBaseException)):
        to_conf(compose([override]))


def test_expand_cells_is_the_product_and_rejects_static_or_unknown_axes():
    conf = ablation.AblateConf(vmap=ablation.VmapConf(pixel_sigma_px=[0.5, 1.0, 2.0],
                                                      gains=["paper", "soft"]))  # fmt: skip
    cells = ablation.expand_cells(conf)
    assert len(cells) == 6
    assert {(c["pixel_sigma_px"], c["gains"]) for c in cells} == {
        (s, g) for s in (0.5, 1.0, 2.0) for g in ("paper", "soft")
    }
    assert all(c["profile"] == conf.cell.profile for c in cells)
    bad = dataclasses.replace(conf, vmap={"num_keypoints": [32, 64]})
    with pytest.raises(ValueError, match="static"):
        ablation.expand_cells(bad)
    with pytest.raises(ValueError, match="gain_sets"):
        ablation.expand_cells(dataclasses.replace(conf, vmap=ablation.VmapConf(gains=["fast"])))


def test_static_axes_reach_the_engine_config():
    conf = ablation.AblateConf(cell=ablation.CellConf(num_keypoints=40, tilt_deg=12.0))
    cfg = ablation.engine_config(conf, ablation.expand_cells(conf)[0])
    assert cfg.num_keypoints == 40 and cfg.world.tilt_deg == 12.0
    assert cfg.num_hypotheses == conf.engine.num_hypotheses
    assert cfg.world.fovy_deg == 35.0 and cfg.world.hinge_range_deg == 120.0
    assert not cfg.unroll_lm and cfg.lm_pass == "fused"
    layout = ablation.EngineConf(unroll_lm=True, lm_pass="materialized")
    cfg = ablation.engine_config(dataclasses.replace(conf, engine=layout))
    assert cfg.unroll_lm and cfg.lm_pass == "materialized"


def test_cell_profile_scales_and_overrides():
    base, _ = ablation.load_profile("sift", PROFILES)
    cell = dataclasses.asdict(ablation.CellConf(profile="sift", pixel_noise_scale=4.0))
    p = ablation.cell_profile(cell, profile_dir=PROFILES)
    assert p.pixel_sigma_px == pytest.approx(4.0 * base.pixel_sigma_px)
    assert p.outlier_rate == base.outlier_rate and p.dropout_rate == base.dropout_rate
    cell.update(pixel_sigma_px=2.0, outlier_rate=0.3, depth_sigma_rel=0.01)
    p = ablation.cell_profile(cell, profile_dir=PROFILES)
    assert (p.pixel_sigma_px, p.outlier_rate, p.depth_sigma_rel) == (2.0, 0.3, 0.01)
    with pytest.raises(ValueError, match="outlier_rate"):
        ablation.cell_profile(dict(cell, outlier_rate=1.5), profile_dir=PROFILES)


def test_profiles_on_disk_are_complete_and_load(tmp_path):
    names = {f.name for f in dataclasses.fields(TrackerProfile)} - {"num_fourier"}
    files = sorted((CONF / "profile").glob("*.yaml"))
    assert {f.stem for f in files} >= {"lk", "lk_anchored", "sift", "xfeat", "xfeat_rotref"}
    import yaml

    for f in files:
        data = yaml.safe_load(f.read_text())
        assert set(data) == names, f
        assert f.read_text().startswith("# "), "profiles carry their measurement header"
        prof, _ = ablation.load_profile(f.stem, PROFILES)
        assert 0 <= prof.outlier_rate < 1 and prof.pixel_sigma_px > 0
    bad = tmp_path / "bad.yaml"
    bad.write_text("pixel_sigma_px: 1.0\npixel_sigma: 2.0\n")
    with pytest.raises(ValueError, match="unknown TrackerProfile fields"):
        ablation.load_profile(str(bad))
    with pytest.raises(ValueError, match="no file"):
        ablation.load_profile("no_such_tracker", PROFILES)
    # The profile directory is explicit (an installed package has no conf/ beside it).
    with pytest.raises(ValueError, match="profile directory"):
        ablation.load_profile("sift")
    with pytest.raises(ValueError, match=f"profile directory {tmp_path / 'nowhere'} does not"):
        ablation.load_profile("sift", tmp_path / "nowhere")


def _fake_sweep(tmp_path: Path) -> Path:
    """Two jobs (profiles) × 3 noise levels × 2 gain sets of made-up counts."""
    rng = np.random.default_rng(0)
    for j, prof in enumerate(["lk_anchored", "sift"]):
        rows = []
        for s in (0.5, 1.0, 2.0):
            for g, (kp, kd) in (("paper", (0.2, 0.3)), ("soft", (0.1, 0.2))):
                k = int(np.clip(50 - 25 * s - 5 * j, 0, 40))  # includes 0 successes
                rows.append({
                    "profile": prof, "pixel_noise_scale": 1.0, "pixel_sigma_px": s,
                    "depth_sigma_rel": None, "outlier_rate": None, "dropout_rate": None,
                    "gains": g, "ransac_threshold_m": 0.02, "tilt_deg": None,
                    "num_keypoints": None, "num_hypotheses": None, "eff_pixel_sigma_px": s,
                    "eff_depth_sigma_rel": 0.005, "eff_outlier_rate": 0.0,
                    "eff_dropout_rate": 0.0, "eff_burst_start_rate": 0.0, "kp": kp, "kd": kd,
                    "worlds": 40, "successes": k, "success_rate": k / 40,
                    "success_ci95_low": ablation.wilson_interval(k, 40)[0],
                    "success_ci95_high": ablation.wilson_interval(k, 40)[1],
                    "dims_correct_rate": 0.9, "median_final_error_translation_m": 0.002,
                    "median_final_error_rotation_deg": 0.3,
                    "median_steps": float(rng.integers(20, 40)),
                    "median_ransac_inliers": 100.0, "engine": {"num_keypoints": 128},
                })  # fmt: skip
        d = tmp_path / str(j)
        d.mkdir()
        (d / "summary.json").write_text(json.dumps(rows))
    return tmp_path


def test_aggregate_collects_every_cell_and_writes_table_and_plots(tmp_path):
    sweep = _fake_sweep(tmp_path)
    rows = ablation.aggregate(sweep)
    assert len(rows) == 12
    with open(sweep / "summary.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 12
    assert {r["job"] for r in table} == {"0", "1"}
    assert {"success_rate", "dims_correct_rate", "median_final_error_translation_m",
            "median_final_error_rotation_deg", "median_steps", "profile", "gains",
            "pixel_sigma_px"} <= set(table[0])  # fmt: skip
    md = (sweep / "summary.md").read_text()
    assert md.count("\n") == 14 and "success (95 % CI)" in md
    for png in ("success_vs_noise.png", "success_vs_gains.png", "success_per_tracker.png"):
        assert (sweep / png).stat().st_size > 5000, png
    assert ablation.varying_axes(rows) == ["profile", "pixel_sigma_px", "gains"]
    # The CLI entry point does the same.
    out = subprocess.run([sys.executable, str(ROOT / "experiments/ablate.py"), "--aggregate",
                          str(sweep)], capture_output=True, text=True, check=True)  # fmt: skip
    assert "12 cells" in out.stdout


def test_aggregate_of_an_empty_directory_fails_clearly(tmp_path):
    with pytest.raises(ValueError, match="no summary.json"):
        ablation.aggregate(tmp_path)


@pytest.mark.slow
def test_smoke_ablation_runs_and_success_falls_as_noise_rises(tmp_path):
    """experiments/ablate.py ablation=smoke end to end (one compile, cold: 1-4 min here)."""
    env = dict(os.environ, MUJOCO_GL="egl")
    subprocess.run(
        [sys.executable, str(ROOT / "experiments/ablate.py"), "ablation=smoke",
         f"hydra.run.dir={tmp_path}"],
        check=True, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    cells = json.loads((tmp_path / "summary.json").read_text())
    cells.sort(key=lambda r: r["eff_pixel_sigma_px"])
    rates = [r["success_rate"] for r in cells]
    assert len(rates) == 3
    assert rates[0] >= 0.6, rates
    assert rates[0] > rates[-1] and rates[0] - rates[-1] >= 0.4, rates
    assert rates[0] >= rates[1] >= rates[2], rates
    with open(tmp_path / "results.csv") as fh:
        worlds = list(csv.DictReader(fh))
    assert len(worlds) == 3 * cells[0]["worlds"]
    # Common random numbers: every cell sees the same worlds (same start/goal draws).
    by_cell = {}
    for w in worlds:
        by_cell.setdefault(w["cell"], []).append(float(w["initial_error_translation_m"]))
    first = by_cell["0"]
    for v in by_cell.values():
        assert v == first
    assert (tmp_path / "summary.md").is_file() and (tmp_path / "success_vs_noise.png").is_file()


def test_app_refuses_a_missing_profile_dir_by_path(tmp_path):
    """The profile directory is a config value (default: the app's conf/profile); a missing one
    stops the app before it compiles, naming the path."""
    missing = tmp_path / "no_profiles"
    out = subprocess.run(
        [sys.executable, str(ROOT / "experiments/ablate.py"), f"profile_dir={missing}",
         f"hydra.run.dir={tmp_path / 'run'}", "aggregate=false"],
        capture_output=True, text=True, timeout=300, env=dict(os.environ, HYDRA_FULL_ERROR="1"),
    )  # fmt: skip
    assert out.returncode != 0
    assert f"profile directory {missing} does not exist" in out.stderr, out.stderr[-2000:]
    assert not (tmp_path / "run" / "summary.json").exists()
