"""Two ablation runs of the same cells, side by side: per cell the two success rates' Wilson
95 % intervals and whether they overlap, and (where both runs kept their per-world rows,
``results.csv``) how many worlds had the same outcome. Used to hold a GPU run against the
CPU-sized run on the same seeds (``scripts/compare_ablations.py``)."""

from __future__ import annotations

import csv
from pathlib import Path

from kpservo.batch.ablation.job import wilson_overlap

CELL_KEYS = ("profile", "pixel_sigma_px", "gains")


def _read(path: Path) -> list[dict]:
    if not path.is_file():
        raise ValueError(f"{path}: not found (an ablation run directory holds summary.csv)")
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _cell(row: dict, keys=CELL_KEYS) -> tuple:
    missing = [k for k in keys if k not in row]
    if missing:
        raise ValueError(f"row has no column(s) {missing}: not an ablation table")
    return tuple(row[k] for k in keys)


def compare_cells(a: list[dict], b: list[dict], keys=CELL_KEYS) -> list[dict]:
    """Rows of two ``summary.csv`` tables (dicts of strings) -> one row per cell both have:
    successes/worlds of each, their Wilson intervals and ``overlap``. A cell in only one
    table is an error (the runs would not be of the same cells)."""
    ia = {_cell(r, keys): r for r in a}
    ib = {_cell(r, keys): r for r in b}
    if set(ia) != set(ib):
        only = sorted(set(ia) ^ set(ib))[:5]
        raise ValueError(f"the two runs have different cells, e.g. {only}")
    out = []
    for cell in sorted(ia):
        row = {k: v for k, v in zip(keys, cell, strict=True)}
        (ka, na), (kb, nb) = ((int(r["successes"]), int(r["worlds"])) for r in (ia[cell], ib[cell]))
        iv_a, iv_b, row["overlap"] = wilson_overlap(ka, na, kb, nb)
        row.update(a_successes=ka, a_worlds=na, a_ci95=list(iv_a))
        row.update(b_successes=kb, b_worlds=nb, b_ci95=list(iv_b))
        out.append(row)
    return out


def compare_worlds(a: list[dict], b: list[dict], keys=CELL_KEYS) -> dict:
    """Per-world rows (``results.csv``) of two runs -> how many (cell, world) pairs had the
    same success and the same dims_correct. Pairs are matched by cell and world index."""
    ka = {(*_cell(r, keys), r["world"]): r for r in a}
    kb = {(*_cell(r, keys), r["world"]): r for r in b}
    common = sorted(set(ka) & set(kb))
    if not common:
        raise ValueError("no (cell, world) pair in both runs")
    same_s = sum(ka[c]["success"] == kb[c]["success"] for c in common)
    same_d = sum(ka[c]["dims_correct"] == kb[c]["dims_correct"] for c in common)
    return {"pairs": len(common), "same_success": same_s, "same_dims_correct": same_d}


def compare_runs(dir_a: str | Path, dir_b: str | Path) -> dict:
    """Two run directories -> {"cells": compare_cells rows, "cells_overlapping": k,
    "worlds": compare_worlds (when both have results.csv) or None}."""
    dir_a, dir_b = Path(dir_a), Path(dir_b)
    cells = compare_cells(_read(dir_a / "summary.csv"), _read(dir_b / "summary.csv"))
    worlds = None
    if (dir_a / "results.csv").is_file() and (dir_b / "results.csv").is_file():
        worlds = compare_worlds(_read(dir_a / "results.csv"), _read(dir_b / "results.csv"))
    return {
        "a": str(dir_a),
        "b": str(dir_b),
        "cells": cells,
        "cells_overlapping": sum(c["overlap"] for c in cells),
        "worlds": worlds,
    }
