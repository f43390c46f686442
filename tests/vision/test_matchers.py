"""Per-frame matchers on images with a known warp (kpservo.vision.matchers)."""

from __future__ import annotations

import numpy as np
import pytest
from vision_synth import affine, apply, texture, warp

from kpservo.vision.matchers import Matcher, make_matcher
from kpservo.vision.matchers.orb import hamming_matrix
from kpservo.vision.matchers.protocol import mutual_nearest
from kpservo.vision.rotref import ransac_inliers_2d

# (name, kwargs, pixel tolerance, least inlier fraction): XFeat keypoints sit on the pixel
# grid (±1 px each side); plain mutual-NN has no ratio test, so it keeps more outliers.
CASES = [
    ("sift", {}, 1.5, 0.85),
    ("orb", {}, 2.0, 0.8),
    ("xfeat", {"top_k": 512}, 3.0, 0.75),
    ("xfeat+lighterglue", {"top_k": 512}, 3.0, 0.85),
]


@pytest.fixture(scope="module")
def matchers():
    return {name: make_matcher(name, **kw) for name, kw, _, _ in CASES}


@pytest.mark.parametrize("name,kw,tol,frac", CASES, ids=[c[0] for c in CASES])
def test_matches_follow_a_known_warp(matchers, tex, name, kw, tol, frac):
    m = matchers[name]
    assert isinstance(m, Matcher)
    h, w = tex.shape[:2]
    A = affine(8.0, (w / 2, h / 2), shift=(6.0, -4.0))
    res = m.match(tex, warp(tex, A))
    assert len(res) >= 40, f"{name}: only {len(res)} matches"
    err = np.linalg.norm(apply(A, res.kpts0) - res.kpts1, axis=1)
    assert np.mean(err < tol) >= frac, f"{name}: {np.mean(err < tol):.2f} within {tol} px"
    # Indices and coordinates agree, and no feature is used twice.
    assert len(np.unique(res.idx0)) == len(res) and len(np.unique(res.idx1)) == len(res)
    assert res.kpts0.dtype == np.float32 and res.scores.shape == (len(res),)


@pytest.mark.parametrize("name", [c[0] for c in CASES])
def test_empty_and_textureless_images_give_no_matches(matchers, tex, name):
    m = matchers[name]
    flat = np.full((120, 160, 3), 90, np.uint8)
    black = np.zeros((120, 160, 3), np.uint8)
    assert len(m.detect(flat)) == 0
    assert len(m.match(flat, black)) == 0
    assert len(m.match(tex, flat)) == 0
    assert len(m.match(flat, tex)) == 0
    tiny = np.zeros((4, 4), np.uint8)
    assert len(m.match(tiny, tiny)) == 0


@pytest.mark.parametrize("name", [c[0] for c in CASES])
def test_mask_restricts_detections(matchers, tex, name):
    m = matchers[name]
    h, w = tex.shape[:2]
    mask = np.zeros((h, w), bool)
    mask[:, : w // 2] = True
    f = m.detect(tex, mask)
    assert len(f) > 10
    assert np.all(f.kpts[:, 0] <= w // 2 + 0.5)
    with pytest.raises(ValueError, match="mask"):
        m.detect(tex, np.ones((3, 3), bool))


def test_sift_is_deterministic_and_ratio_prunes(tex):
    A = affine(5.0, (160, 120))
    img2 = warp(tex, A)
    a = make_matcher("sift").match(tex, img2)
    b = make_matcher("sift").match(tex, img2)
    np.testing.assert_array_equal(a.idx0, b.idx0)
    np.testing.assert_array_equal(a.idx1, b.idx1)
    strict = make_matcher("sift", ratio=0.6).match(tex, img2)
    assert 0 < len(strict) < len(a)
    mutual = make_matcher("sift", mutual=True).match(tex, img2)
    assert set(zip(mutual.idx0, mutual.idx1)) <= set(zip(a.idx0, a.idx1))


def test_different_scenes_give_few_consistent_matches(matchers):
    """Two unrelated textures: whatever survives the tests must not fit one warp."""
    a, b = texture(seed=1), texture(seed=2)
    res = matchers["sift"].match(a, b)
    same = matchers["sift"].match(a, warp(a, affine(3.0, (160, 120))))
    inl = ransac_inliers_2d(res.kpts0, res.kpts1, model="similarity", threshold_px=3.0)
    inl_same = ransac_inliers_2d(same.kpts0, same.kpts1, model="similarity", threshold_px=3.0)
    assert inl.sum() < 8 and inl_same.sum() > 10 * max(inl.sum(), 1)


def test_hamming_matrix_against_popcount():
    rng = np.random.default_rng(0)
    d0 = rng.integers(0, 256, (7, 32), dtype=np.uint8)
    d1 = rng.integers(0, 256, (5, 32), dtype=np.uint8)
    ref = np.array([[np.unpackbits(a ^ b).sum() for b in d1] for a in d0])
    np.testing.assert_array_equal(hamming_matrix(d0, d1), ref)


def test_mutual_nearest_against_brute_force():
    rng = np.random.default_rng(1)
    d = rng.random((30, 25))
    i0, i1, dist = mutual_nearest(d)
    ref = [
        (i, j) for i in range(30) for j in range(25) if d[i].argmin() == j and d[:, j].argmin() == i
    ]
    assert list(zip(i0, i1)) == ref
    np.testing.assert_allclose(dist, d[i0, i1])
    i0r, _, _ = mutual_nearest(d, ratio=0.5)
    assert set(i0r) <= set(i0)
    assert mutual_nearest(np.zeros((0, 4)))[0].shape == (0,)


def test_unknown_matcher_and_bad_images():
    with pytest.raises(ValueError, match="unknown matcher"):
        make_matcher("surf")
    m = make_matcher("sift")
    with pytest.raises(ValueError, match="uint8"):
        m.detect(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        m.detect(np.zeros((10, 10, 4), np.uint8))


def test_lighterglue_weights_are_the_packaged_ones():
    """LighterGlue loads with strict=False upstream: check a weight really came from the file."""
    import torch

    from kpservo.vision.matchers.xfeat import _weights_dir, load_lighterglue

    glue = load_lighterglue("cpu")
    state = torch.load(_weights_dir() / "xfeat-lighterglue.pt", map_location="cpu")
    net = glue.net.state_dict()
    loaded = [k for k in net if "matcher." + k in state]
    assert len(loaded) >= len(net) - 1  # all but the derived buffer confidence_thresholds
    for k in loaded:
        torch.testing.assert_close(net[k], state["matcher." + k])
