"""The report's figures (matplotlib, Agg), as PNG bytes.

* `rigidity_figure` — the paper's Fig. 4: distance curves between a seed path
  and every other path of the first pass (flat for paths on the seed's body,
  varying across a joint), and their rigidity integrals against T_sp.
* `ellipsoid_count_figure` — ellipsoids per frame through the split and match
  repairs of the first pass.
* `bone_length_figure` — every bone's length over time.
* `timing_figure` — time per pipeline stage.
"""

from __future__ import annotations

import io

import numpy as np

__all__ = ["body_palette", "bone_length_figure", "ellipsoid_count_figure", "rigidity_figure", "timing_figure"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def body_palette(n: int) -> list[str]:
    """A distinct colour per body (tab20, then repeating), as ``#rrggbb``."""
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    cmap = colormaps["tab20"]
    order = list(range(0, 20, 2)) + list(range(1, 20, 2))  # strong colours first
    return [to_hex(cmap(order[b % 20])) for b in range(n)]


def _png(fig) -> bytes:
    buf = io.BytesIO()
    # Fixed metadata: the same figure gives the same bytes.
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    _pyplot().close(fig)
    return buf.getvalue()


def seed_path(centres: np.ndarray) -> int:
    """The path nearest the subject's centre of gravity in frame 0 (the paper's first seed)."""
    c = centres[0]
    return int(np.argmin(np.linalg.norm(c - c.mean(axis=0), axis=1)))


def rigidity_figure(params: np.ndarray, body: np.ndarray, integrals: np.ndarray, t_sp: float,
                    fps: float, palette: list[str]) -> bytes:
    """Distance curves from the seed path and the integrals against T_sp.

    Parameters
    ----------
    params : ndarray [T, N, 10]
        The first pass's ellipsoids (world units).
    body : ndarray [N]
        Body of each path (-1: none).
    integrals : ndarray [N, N]
        Rigidity integrals I(s, k) (world units).
    t_sp : float
        The pass's threshold T_sp (world units).
    """
    plt = _pyplot()
    centres = params[..., :3]
    t = np.arange(len(centres)) / fps
    s = seed_path(centres)
    others = [k for k in range(centres.shape[1]) if k != s]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    for k in others:
        d = np.linalg.norm(centres[:, k] - centres[:, s], axis=1)
        same = body[k] == body[s] and body[s] >= 0
        colour = palette[body[k]] if body[k] >= 0 else "#888888"
        ax1.plot(t, d - d.mean(), color=colour, lw=1.6 if same else 0.9, ls="-" if same else "--")
    ax1.set_xlabel("time (s)")
    ax1.set_ylabel("distance to the seed path − its mean")
    ax1.set_title(f"distance curves from seed path {s} (solid: same body)")
    order = sorted(others, key=lambda k: integrals[s, k])
    vals = [integrals[s, k] for k in order]
    cols = [palette[body[k]] if body[k] >= 0 else "#888888" for k in order]
    ax2.bar(range(len(order)), vals, color=cols)
    ax2.axhline(t_sp, color="k", lw=1, ls=":", label=f"T_sp = {t_sp:.3g}")
    ax2.set_xticks(range(len(order)), [str(k) for k in order], fontsize=7)
    ax2.set_xlabel("path")
    ax2.set_ylabel("rigidity integral I(seed, k)")
    ax2.set_title("integrals against T_sp (below: rigid with the seed)")
    ax2.legend(loc="upper left")
    return _png(fig)


def ellipsoid_count_figure(raw_counts: np.ndarray, splits: np.ndarray, merges: np.ndarray,
                           final_count: int, fps: float) -> bytes:
    """Ellipsoids per frame: found by the frame's own split, repaired by splits
    and merges, and the count kept."""
    plt = _pyplot()
    t = np.arange(len(raw_counts)) / fps
    fig, ax = plt.subplots(figsize=(5, 3.2), constrained_layout=True)
    ax.plot(t, raw_counts, label="before repairs", color="#1f77b4")
    ax.plot(t, splits, label="split repairs", color="#ff7f0e")
    ax.plot(t, merges, label="merge repairs", color="#2ca02c")
    ax.axhline(final_count, color="k", ls=":", lw=1, label=f"tracked ({final_count})")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("ellipsoids / repairs")
    ax.set_title("ellipsoids per frame (first pass)")
    ax.legend(fontsize=8)
    return _png(fig)


def bone_length_figure(joints: np.ndarray, parents: np.ndarray, names: list[str], fps: float,
                       palette: list[str]) -> bytes:
    """Length of every bone (joint to parent joint) over time."""
    plt = _pyplot()
    t = np.arange(len(joints)) / fps
    fig, ax = plt.subplots(figsize=(5, 3.2), constrained_layout=True)
    for j in range(1, len(parents)):
        length = np.linalg.norm(joints[:, j] - joints[:, parents[j]], axis=1)
        ax.plot(t, length, color=palette[j], label=names[j])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("bone length (world units)")
    ax.set_title("bone lengths")
    if len(parents) <= 16:
        ax.legend(fontsize=6, ncol=2)
    return _png(fig)


def timing_figure(timings: dict[str, float]) -> bytes:
    """Seconds per stage, in the order the pipeline runs them."""
    plt = _pyplot()
    stages = list(timings)
    fig, ax = plt.subplots(figsize=(5, 3.2), constrained_layout=True)
    ax.barh(range(len(stages)), [timings[s] for s in stages], color="#4c72b0")
    ax.set_yticks(range(len(stages)), stages)
    ax.invert_yaxis()
    ax.set_xlabel("seconds")
    ax.set_title(f"time per stage (total {sum(timings.values()):.1f} s)")
    return _png(fig)
