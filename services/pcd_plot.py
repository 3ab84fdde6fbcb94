"""Drawing a PCD decomposition like the source paper's figures: the CHOP cuts,
the pieces they leave, and the collections MERGE links them into."""
from __future__ import annotations

import numpy as np


def _clip_line(normal, offset, lo, hi):
    """Segment of the line normal·x = offset inside the box [lo, hi] (2-D)."""
    pts = []
    for axis in (0, 1):
        other = 1 - axis
        if abs(normal[other]) < 1e-15:
            continue
        for v in (lo[axis], hi[axis]):
            u = (offset - normal[axis] * v) / normal[other]
            if lo[other] - 1e-9 <= u <= hi[other] + 1e-9:
                p = np.empty(2)
                p[axis], p[other] = v, u
                pts.append(p)
    if len(pts) < 2:
        return None
    pts = np.array(pts)
    direction = np.array([-normal[1], normal[0]])
    t = pts @ direction
    return pts[np.argmin(t)], pts[np.argmax(t)]


def _ellipse(ax, mean, cov, color):
    lam, V = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, 80)
    circle = np.stack([np.cos(t), np.sin(t)])
    pts = mean[:, None] + V @ (2.0 * np.sqrt(np.maximum(lam, 0))[:, None] * circle)
    ax.plot(pts[0], pts[1], color=color, lw=1.0)


def plot_decomposition(X, model, path, title: str | None = None):
    """Write a three-panel PNG: CHOP cuts, pieces, collections."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    X = np.asarray(X, dtype=np.float64)
    d = X.shape[1]
    if d == 1:
        P = np.c_[X[:, 0], np.zeros(len(X))]
        basis = None
    elif d == 2:
        P, basis = X, np.eye(2)
    else:  # the first two principal axes
        mu = X.mean(axis=0)
        _, V = np.linalg.eigh(np.cov((X - mu).T))
        basis = V[:, ::-1][:, :2]
        P = (X - mu) @ basis
    cmap = plt.get_cmap("tab20")
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.2))
    chops = [s for s in model.history_ if s.kind == "chop"]
    ax = axes[0]
    ax.scatter(P[:, 0], P[:, 1], s=4, c="0.6", lw=0)
    if d == 2:
        for i, step in enumerate(chops):
            members = X[step.detail["members"]]
            seg = _clip_line(step.detail["normal"], step.detail["offset"], members.min(0), members.max(0))
            if seg is None:
                continue
            (x0, y0), (x1, y1) = seg
            depth = step.detail["depth"]
            ax.plot([x0, x1], [y0, y1], color=plt.get_cmap("viridis")(min(depth / 8.0, 1.0)),
                    lw=max(2.5 - 0.25 * depth, 0.6))
        ax.set_title(f"1. CHOP: {len(chops)} kept cuts (colour: depth)")
    else:
        ax.set_title(f"1. CHOP: {len(chops)} kept cuts (not drawable in {d}-D)")
    ax = axes[1]
    pl = model.piece_labels_
    ax.scatter(P[:, 0], P[:, 1], s=4, c=[cmap(p % 20) for p in pl], lw=0)
    if d == 2:
        for p in range(model.n_pieces_):
            _ellipse(ax, model.piece_means_[p], model.piece_covariances_[p], cmap(p % 20))
    repairs = sum(1 for s in model.history_ if s.kind == "repair")
    ax.set_title(f"2. pieces after reassignment and {repairs} repairs: {model.n_pieces_}")
    ax = axes[2]
    ax.scatter(P[:, 0], P[:, 1], s=4, c=[cmap(c % 10 * 2) for c in model.labels_], lw=0)
    links = [s for s in model.history_ if s.kind == "link"]
    if d == 2:
        for s in links:
            a, b = s.detail["a"], s.detail["b"]
            same = model.piece_collection_[a] == model.piece_collection_[b]
            ma, mb = model.piece_means_[a], model.piece_means_[b]
            ax.plot([ma[0], mb[0]], [ma[1], mb[1]], color="k" if same else "r", lw=0.4 + 1.6 * s.detail["strength"],
                    alpha=0.8 if same else 0.35, ls="-" if same else ":")
    ax.set_title(f"3. MERGE: {model.n_clusters_} collections (links: black kept, red cut)")
    for ax in axes:
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title or f"PCD: {len(X)} points, {d}-D, DL {model.description_length_:.0f} bits")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
