"""Figures like the paper's Fig. 5 (intrinsic curves) and Fig. 8 (CED curves).

matplotlib is imported lazily with the non-interactive Agg backend; files are written
atomically.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

from .intrinsic import IntrinsicCurves
from .metrics import CEDCurve

__all__ = ["plot_intrinsic", "plot_ced", "plot_ced_panels", "plot_image_rows", "pyplot",
           "save_figure"]


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (files only, no display;
    matplotlib is imported here, not with the package)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | os.PathLike[str]) -> None:
    """Write ``fig`` to ``path`` (format from the suffix, 120 dpi, tight box) atomically:
    a reader never sees a half-written file."""
    from ..atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight")


def plot_intrinsic(
    curves: Sequence[IntrinsicCurves], path: str | os.PathLike[str], title: str = ""
) -> None:
    """Compactness, generalization and specificity against the number of components."""
    plt = pyplot()
    regions = sorted({r for c in curves for r in c.generalization_regions})
    n = 3 + len(regions)
    ncol = min(n, 3)
    nrow = -(-n // ncol)
    fig, grid = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.6 * nrow), squeeze=False)
    axes = grid.ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    axes = axes[:n]
    for c in curves:
        axes[0].plot(c.ks, 100 * c.compactness, label=c.name)
        axes[1].plot(c.ks, c.generalization, label=c.name)
        axes[2].plot(c.ks, c.specificity, label=c.name)
        for i, r in enumerate(regions):
            if r in c.generalization_regions:
                axes[3 + i].plot(c.ks, c.generalization_regions[r][0], label=c.name)
    axes[0].set(title="Compactness", ylabel="variance retained (%)")
    axes[1].set(title="Generalization (whole)", ylabel="mean per-vertex error (mm)")
    axes[2].set(title="Specificity", ylabel="mean per-vertex error (mm)")
    for i, r in enumerate(regions):
        axes[3 + i].set(title=f"Generalization ({r})", ylabel="mean per-vertex error (mm)")
    for ax in axes:
        ax.set_xlabel("number of components")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def _draw_ced(ax, curves: dict[str, CEDCurve], xlabel: str, title: str) -> None:
    """One CED axes: a line per method, AUC and failure rate in the legend."""
    for name, c in curves.items():
        ax.plot(c.thresholds, c.fraction,
                label=f"{name} (AUC {c.auc_simpson:.3f}, fail {100 * c.failure_rate:.2f}%)")
    ax.set(xlabel=xlabel or "normalised dense vertex error", ylabel="fraction of vertices",
           ylim=(0, 1), xlim=(0, float(max(c.thresholds[-1] for c in curves.values()))))
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")


def plot_ced(
    curves: dict[str, CEDCurve], path: str | os.PathLike[str], title: str = "", xlabel: str = ""
) -> None:
    """Cumulative error distributions, one line per method, AUC / failure in the legend."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 4.0))
    _draw_ced(ax, curves, xlabel, title)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_ced_panels(
    panels: dict[str, dict[str, CEDCurve]], path: str | os.PathLike[str], title: str = "",
    xlabel: str = "", columns: int | None = None,
) -> None:
    """Several CED plots in a grid (e.g. the paper's Fig. 8 a and b): panel title ->
    {method: curve}; ``columns`` per row (default: all in one row)."""
    plt = pyplot()
    n = len(panels)
    ncol = min(n, columns or n)
    nrow = -(-n // ncol)
    fig, grid = plt.subplots(nrow, ncol, figsize=(5.2 * ncol, 4.2 * nrow), squeeze=False)
    axes = grid.ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    for ax, (ptitle, curves) in zip(axes, panels.items(), strict=False):
        _draw_ced(ax, curves, xlabel, ptitle)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_image_rows(rows: dict[str, object], path: str | os.PathLike[str], title: str = "",
                    colorbar: tuple[str, float] | None = None) -> None:
    """Images stacked in rows, each with a label on its left (e.g. error maps per model);
    ``colorbar`` = (label, max value) adds a shared viridis scale from 0."""
    plt = pyplot()
    n = len(rows)
    first = next(iter(rows.values()))
    h, w = first.shape[:2]
    fig, axes = plt.subplots(n, 1, figsize=(2.2 + 9 * w / max(w, h) * 0.6, 9 * 0.6 * n * h / w
                                            + 0.8), squeeze=False)
    for ax, (label, im) in zip(axes[:, 0], rows.items(), strict=True):
        ax.imshow(im)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_ylabel(label, rotation=0, ha="right", va="center", fontsize=9)
    if colorbar is not None:
        import matplotlib as mpl

        label, vmax = colorbar
        sm = mpl.cm.ScalarMappable(norm=mpl.colors.Normalize(0, vmax), cmap="viridis")
        fig.colorbar(sm, ax=axes[:, 0].tolist(), label=label, fraction=0.03)
    if title:
        fig.suptitle(title)
    save_figure(fig, path)
    plt.close(fig)
