"""Pictures of an identified chain: the discovered kinematic tree beside the true one
(matplotlib, Agg) and a rerun recording of the keypoints coloured by group with the estimated
joint axes drawn beside the true ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kpservo.viz.figures import plt, save_figure

_OK, _BAD = "#2a9d4b", "#c0392b"


def _group_colours(k: int) -> np.ndarray:
    """k distinct RGB uint8 colours (tab10, then tab20)."""
    cmap = plt.get_cmap("tab10" if k <= 10 else "tab20")
    return (np.array([cmap(i % cmap.N)[:3] for i in range(k)]) * 255).astype(np.uint8)


def _layout(parents: dict[int, int], root: int = 0) -> dict[int, tuple[float, float]]:
    """Node -> (x, y): depth down the page, children spread left to right."""
    children: dict[int, list[int]] = {}
    for c, p in parents.items():
        children.setdefault(p, []).append(c)
    pos: dict[int, tuple[float, float]] = {}
    nxt = [0.0]

    def place(v, depth):
        kids = sorted(children.get(v, []))
        for k in kids:
            place(k, depth + 1)
        if kids:
            x = float(np.mean([pos[k][0] for k in kids]))
        else:
            x, nxt[0] = nxt[0], nxt[0] + 1.0
        pos[v] = (x, -float(depth))

    place(root, 0)
    return pos


def tree_figure(path: str | Path, model, structure: dict, title: str = "") -> Path:
    """The identified tree (left; edges green where they join the right two links with the
    right joint type, red otherwise, each labelled with its type, dimensions and axis error)
    beside the true serial chain (right). ``structure``: ``identify.metrics.score_structure``."""
    seg = model.segmentation
    node_link = structure["node_link"]
    types = structure["joint_types"]
    err = structure["axis_angle_error_deg"]
    fig, (ax, ax_true) = plt.subplots(1, 2, figsize=(9, 4.8))
    parents = {j.child: j.parent for j in model.joints}
    pos = _layout(parents)
    for j in model.joints:
        (x0, y0), (x1, y1) = pos[j.parent], pos[j.child]
        p, c = node_link[j.parent], node_link[j.child]
        good = p is not None and c == (p + 1) and types[c - 1] == j.joint_type
        ax.plot([x0, x1], [y0, y1], color=_OK if good else _BAD, lw=2.5, zorder=1)
        label = f"{j.joint_type}\nd_r={j.d_r} d_t={j.d_t}"
        if good and err[c - 1] is not None:
            label += f"\naxis {err[c - 1]:.2f}°"
        ax.text((x0 + x1) / 2 + 0.06, (y0 + y1) / 2, label, fontsize=8, va="center")
    for v, (x, y) in pos.items():
        g = int(model.node_group[v])
        n_kp = int(np.sum(seg.labels == g)) if g >= 0 else 0
        name = "camera" if g < 0 else f"group {g} ({n_kp} kp)"
        link = node_link[v]
        sub = "" if link is None else f"\n→ link {link}"
        face = "#dddddd" if g < 0 else "#ffffff"
        ax.text(x, y, name + sub, ha="center", va="center", fontsize=8, zorder=2,
                bbox={"boxstyle": "round", "fc": face, "ec": "#333333"})  # fmt: skip
    verdict = "exact" if structure["exact"] else "not exact"
    ax.set_title(f"identified ({verdict}, ARI {structure['ari']:.3f})", fontsize=10)
    n = len(types)
    for i in range(n + 1):
        box = {"boxstyle": "round", "fc": "#ffffff", "ec": "#333333"}
        name = "base" if i == 0 else f"link {i}"
        ax_true.text(0, -i, name, ha="center", va="center", fontsize=8, bbox=box)
        if i:
            ax_true.plot([0, 0], [-(i - 1), -i], color="#555555", lw=2.5, zorder=0)
            ax_true.text(0.06, -(i - 0.5), types[i - 1], fontsize=8, va="center")
    ax_true.set_title("true chain", fontsize=10)
    for a in (ax, ax_true):
        a.set_xlim(min(x for x, _ in pos.values()) - 0.8, max(x for x, _ in pos.values()) + 1.2)
        a.set_ylim(-max(n, -min(y for _, y in pos.values())) - 0.6, 0.6)
        a.axis("off")
    if title:
        fig.suptitle(title, fontsize=11)
    return save_figure(fig, path)


def log_chain_rerun(path: str | Path, tracks, model, structure: dict, every: int = 1) -> Path:
    """A rerun recording of an identified chain: ``world/keypoints`` per identification frame
    (timeline ``ident_step``, points coloured by their group, grey where unassigned), and, static,
    the estimated joint axes (``world/axes/estimated``, through the axis point for a revolute
    joint, from the child group's centroid for a prismatic one) beside the true ones
    (``world/axes/true``), 0.3 m long, camera frame at frame 0 (OpenCV axes)."""
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("kpservo_chain")
    rec.save(str(path))
    seg = model.segmentation
    colours = _group_colours(max(seg.num_groups, 1))
    col = np.where(seg.labels[:, None] >= 0, colours[np.maximum(seg.labels, 0)], 128)
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    for k in range(0, tracks.P.shape[0], max(1, int(every))):
        rec.set_time("ident_step", sequence=k)
        m = tracks.visible[k] & np.all(np.isfinite(tracks.P[k]), axis=1)
        rec.log("world/keypoints", rr.Points3D(tracks.P[k][m], colors=col[m], radii=0.004))
    L = 0.3
    est_o, est_v = [], []
    for j in model.joints:
        if j.joint_type not in ("revolute", "prismatic"):
            continue
        g = int(model.node_group[j.child])
        origin = j.point_cam if j.point_cam is not None else np.nanmean(
            seg.points0[seg.labels == g], axis=0)  # fmt: skip
        est_o.append(origin - 0.5 * L * j.axis_cam)
        est_v.append(L * j.axis_cam)
    if est_o:
        rec.log("world/axes/estimated", rr.Arrows3D(origins=est_o, vectors=est_v,
                colors=[0, 160, 255]), static=True)  # fmt: skip
    true_o = tracks.points_cam - 0.5 * L * tracks.axes_cam
    rec.log("world/axes/true", rr.Arrows3D(origins=true_o, vectors=L * tracks.axes_cam,
            colors=[255, 140, 0]), static=True)  # fmt: skip
    rec.flush()
    rec.disconnect()
    return path
