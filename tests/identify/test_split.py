"""Splitting a group that holds two bodies (kpservo.identify.split) on a synthetic chain."""

from __future__ import annotations

import numpy as np

from kpservo.identify.chains import make_chain
from kpservo.identify.segment import SegmentConfig, adjusted_rand_index, regroup
from kpservo.identify.split import propose_split


def test_two_links_in_one_group_come_apart():
    c = make_chain(
        np.random.default_rng(4), num_links=2, outlier_rate=0.0, short_track_fraction=0.0,
        depth_sigma_rel=0.01,
    )  # fmt: skip
    cfg = SegmentConfig(depth_sigma_rel=0.01)
    merged = np.minimum(c.labels, 1)  # links 1 and 2 as one group
    seg = regroup(c.P, c.visible, merged, cfg)
    g = int(seg.labels[c.labels == 1][0])
    out = propose_split(c.P, c.visible, seg, g, cfg)
    assert out is not None
    a, b, fit_a, fit_b = out
    assert not (a & b).any() and np.array_equal(a | b, seg.labels == g)
    members = seg.labels == g
    split = np.where(a, 1, 2)[members]
    assert adjusted_rand_index(c.labels[members], split) > 0.9
    assert fit_a[2].mean() > 0.9 and fit_b[2].mean() > 0.9  # poses ok in most frames
