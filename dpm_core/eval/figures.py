"""Figures of the evaluation report (matplotlib, no pyplot: no display or global state needed).

Functions return a :class:`matplotlib.figure.Figure`; the caller saves it (``fig.savefig``)."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from . import summary

_COST_LABEL = {"t_total": "total time (s): tracing + search + estimation", "photons": "stored photons"}


def speed_accuracy(rows: list[dict], metric: str, title: str) -> Figure:
    """Error against total time and against photon count, log-log, one line per method; the Pareto
    front over every (method, budget) point drawn as a black staircase through circled points."""
    fig = Figure(figsize=(11, 4.4), dpi=110)
    groups = summary.by_method(rows)
    ylab = {"psnr": "10^(-PSNR/10)", "ssim": "1 - SSIM"}.get(metric, metric)
    for ax, cost in zip(fig.subplots(1, 2), ("t_total", "photons")):
        for name, rs in sorted(groups.items()):
            c, e = summary.method_curve(rs, metric, cost)
            o = np.argsort(c)
            ok = (c[o] > 0) & (e[o] > 0)
            style = "-" if rs[0]["family"] == "learned" else ("--" if rs[0]["family"] == "progressive" else ":")
            ax.plot(c[o][ok], e[o][ok], style, marker="o", ms=3.5, lw=1.3, label=name)
        front = summary.pareto_points(rows, metric, cost)
        fc = np.array([float(r[cost]) for r in front])
        fe = np.array([summary.error_value(r, metric) for r in front])
        ok = (fc > 0) & (fe > 0)
        if ok.any():
            ax.step(fc[ok], fe[ok], where="post", color="k", lw=0.8, alpha=0.6)
            ax.plot(fc[ok], fe[ok], "o", mfc="none", mec="k", ms=9, mew=1.2, label="Pareto front")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(_COST_LABEL[cost])
        ax.set_ylabel(ylab)
        ax.grid(True, which="both", alpha=0.25)
    fig.axes[1].legend(fontsize=7, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def image_grid(columns: list[tuple[str, np.ndarray, np.ndarray | None]], window: tuple[int, int, int],
               title: str) -> Figure:
    """Columns ``(label, tone-mapped image uint8 [H, W, 3], error map uint8 or None)``; rows: the
    image with the inset's box, the zoomed inset (``window`` = row, col, size), the error map."""
    r0, c0, s = window
    n = len(columns)
    fig = Figure(figsize=(1.9 * n, 6.0), dpi=110)
    axes = np.atleast_2d(fig.subplots(3, n, squeeze=False))
    for j, (label, img, err) in enumerate(columns):
        a0, a1, a2 = axes[0, j], axes[1, j], axes[2, j]
        a0.imshow(img, interpolation="nearest")
        a0.add_patch(_box(r0, c0, s))
        a0.set_title(label, fontsize=7)
        a1.imshow(img[r0:r0 + s, c0:c0 + s], interpolation="nearest")
        for a in (a0, a1, a2):
            a.set_xticks([])
            a.set_yticks([])
        if err is not None:
            a2.imshow(err, interpolation="nearest")
        else:
            a2.set_frame_on(False)   # the reference has no error map
    axes[0, 0].set_ylabel("image", fontsize=7)
    axes[1, 0].set_ylabel("brightest caustic (zoom)", fontsize=7)
    axes[2, 0].set_ylabel("relMSE, log 1e-4..1", fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def _box(r0: int, c0: int, s: int):
    from matplotlib.patches import Rectangle

    return Rectangle((c0 - 0.5, r0 - 0.5), s, s, fill=False, ec="cyan", lw=1.0)
