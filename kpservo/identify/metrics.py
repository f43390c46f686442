"""Joint-estimation metrics in the style of PARIS (Liu et al., ICCV 2023): axis direction
error ignoring the sign, and the distance between two 3-D lines (for revolute axes).
NumPy float64."""

from __future__ import annotations

import numpy as np


def axis_angle_error_deg(axis_a: np.ndarray, axis_b: np.ndarray) -> float:
    """Angle between two axis directions (3,) (any length > 0), sign ignored:
    acos(|a · b| / (|a| |b|)) in degrees, in [0, 90]."""
    a, b = np.asarray(axis_a, float), np.asarray(axis_b, float)
    if a.shape != (3,) or b.shape != (3,):
        raise ValueError(f"axes must be (3,) vectors, got {a.shape} and {b.shape}")
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if not (na > 0 and nb > 0):
        raise ValueError("axes must be non-zero")
    return float(np.degrees(np.arccos(np.clip(abs(a @ b) / (na * nb), 0.0, 1.0))))


def line_distance(
    point_a: np.ndarray,
    dir_a: np.ndarray,
    point_b: np.ndarray,
    dir_b: np.ndarray,
    parallel_tol: float = 1e-9,
) -> float:
    """Shortest distance (metres) between the infinite lines point_a + s dir_a and
    point_b + s dir_b (all (3,)).

    Skew or intersecting lines: |(p_b − p_a) · n| / |n| with n = d_a × d_b. Parallel lines
    (|sin angle| < ``parallel_tol``): |(p_b − p_a) × d_a| / |d_a|. The distance between lines
    is discontinuous at parallel (a tiny tilt in their common plane makes them meet), as in
    PARIS's axis-position metric; the tolerance decides which side a near-parallel pair is on.
    """
    pa, da, pb, db = (np.asarray(x, float) for x in (point_a, dir_a, point_b, dir_b))
    for name, x in (("point_a", pa), ("dir_a", da), ("point_b", pb), ("dir_b", db)):
        if x.shape != (3,):
            raise ValueError(f"{name} must be a (3,) vector, got {x.shape}")
    na, nb = np.linalg.norm(da), np.linalg.norm(db)
    if not (na > 0 and nb > 0):
        raise ValueError("line directions must be non-zero")
    w = pb - pa
    n = np.cross(da, db)
    if np.linalg.norm(n) < parallel_tol * na * nb:
        return float(np.linalg.norm(np.cross(w, da)) / na)
    return float(abs(w @ n) / np.linalg.norm(n))


# --------------------------------------------------------------------------------------------
# Structure of an identified chain against the truth
# --------------------------------------------------------------------------------------------


def match_groups(labels_true: np.ndarray, labels_found: np.ndarray, node_group) -> list:
    """-> for each tree node, the true link most of its keypoints belong to (majority vote), or
    None for a node with no keypoints (the camera root) or none it was given."""
    labels_true, labels_found = np.asarray(labels_true), np.asarray(labels_found)
    out = []
    for g in node_group:
        m = labels_found == g
        out.append(None if g < 0 or not m.any() else int(np.bincount(labels_true[m]).argmax()))
    return out


def structure_ok(edges, node_link: list, num_joints: int, types_true) -> tuple[bool, bool, bool]:
    """Is the found serial structure the true one? ``edges`` [(parent, child, type)] over
    nodes, ``node_link`` from ``match_groups``, the truth a serial chain 0 → 1 → … → n whose
    joint i+1 (links i → i+1) has type ``types_true[i]`` -> (groups, tree, types) right, each
    implying the one before: groups = one node per link with node 0 the base; tree = the edges
    are exactly the chain's; types = every edge's type is its joint's."""
    n = num_joints
    groups = len(node_link) == n + 1 and node_link[0] == 0
    groups = groups and sorted(x for x in node_link if x is not None) == list(range(n + 1))
    mapped = {(node_link[p], node_link[c]) for p, c, _ in edges}
    tree = groups and mapped == {(i - 1, i) for i in range(1, n + 1)}
    types = tree and all(types_true[node_link[c] - 1] == k for _, c, k in edges)
    return bool(groups), bool(tree), bool(types)


def score_structure(model, tracks) -> dict:
    """An ``identify.articulated.ArticulatedModel`` against the truth of its tracks
    (``sim.chain_tracks.ChainTracks``) -> the ``structure`` section of a chain run:

    exact (groups, tree and joint types all right), groups_ok, tree_ok, joint_types (true),
    found_types (edges in tree order), axis_angle_error_deg and axis_line_distance_m (per true
    joint; None where no edge of the right type joins its two links, or for a prismatic
    joint's line), ari (keypoint groups against the true links, background = link 0),
    num_groups, and M_max_abs_err (largest |M| entry error against q̇ = u, axis sign ignored;
    exact structures only, else None).
    """
    from kpservo.identify.segment import adjusted_rand_index

    seg = model.segmentation
    n = len(tracks.joint_types)
    node_link = match_groups(tracks.labels, seg.labels, model.node_group)
    edges = [(j.parent, j.child, j.joint_type) for j in model.joints]
    g_ok, t_ok, k_ok = structure_ok(edges, node_link, n, tracks.joint_types)
    axis_err: list = [None] * n
    line_m: list = [None] * n
    for j in model.joints:
        p, c = node_link[j.parent], node_link[j.child]
        if p is None or c is None or c != p + 1 or j.joint_type != tracks.joint_types[c - 1]:
            continue
        axis_err[c - 1] = axis_angle_error_deg(j.axis_cam, tracks.axes_cam[c - 1])
        if j.joint_type == "revolute":
            line_m[c - 1] = line_distance(
                j.point_cam, j.axis_cam, tracks.points_cam[c - 1], tracks.axes_cam[c - 1]
            )
    m_err = None
    if k_ok and model.q.shape[1] == n:
        rows = [node_link[model.joints[i].child] - 1 for i in model.q_joint]
        M = np.zeros((n, model.M.shape[1]))
        M[rows] = model.M
        m_err = float(np.max(np.abs(np.abs(M) - np.eye(n, M.shape[1]))))
    return {
        "exact": k_ok,
        "groups_ok": g_ok,
        "tree_ok": t_ok,
        "joint_types": list(tracks.joint_types),
        "found_types": [k for _, _, k in edges],
        "axis_angle_error_deg": axis_err,
        "axis_line_distance_m": line_m,
        "ari": adjusted_rand_index(tracks.labels, seg.labels),
        "num_groups": int(seg.num_groups),
        "node_link": node_link,
        "M_max_abs_err": m_err,
    }
