"""compare_cells / compare_worlds: Wilson overlap per cell and per-world agreement."""

import pytest

from kpservo.batch.ablation.compare import compare_cells, compare_worlds


def _row(profile, sigma, k, n):
    return {"profile": profile, "pixel_sigma_px": sigma, "gains": "paper", "successes": str(k),
            "worlds": str(n)}  # fmt: skip


def test_overlap_follows_the_wilson_intervals():
    # 64/64 vs 60/64 overlap (Wilson [0.94, 1] and [0.85, 0.98]); 64/64 vs 20/64 do not.
    a = [_row("sift", "1.0", 64, 64), _row("sift", "2.0", 64, 64)]
    b = [_row("sift", "1.0", 60, 64), _row("sift", "2.0", 20, 64)]
    rows = {r["pixel_sigma_px"]: r for r in compare_cells(a, b)}
    assert rows["1.0"]["overlap"] and not rows["2.0"]["overlap"]
    lo, hi = rows["2.0"]["b_ci95"]
    assert lo < 20 / 64 < hi


def test_different_cells_are_refused():
    with pytest.raises(ValueError, match="different cells"):
        compare_cells([_row("sift", "1.0", 1, 2)], [_row("xfeat", "1.0", 1, 2)])


def test_worlds_matched_by_cell_and_index():
    def w(world, s):
        return {"profile": "sift", "pixel_sigma_px": "1.0", "gains": "paper", "world": world,
                "success": s, "dims_correct": "1"}  # fmt: skip

    res = compare_worlds([w("0", "1"), w("1", "0"), w("2", "1")], [w("1", "0"), w("0", "0")])
    assert res == {"pairs": 2, "same_success": 1, "same_dims_correct": 2}
