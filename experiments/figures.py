"""Figures shared by the experiment commands and the report (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def savefig_atomic(fig, path: str | Path, *, dpi: int) -> Path:
    """Saves a matplotlib figure as PNG through ``mtjax.files.atomic_write`` (no half-written image)."""
    from mtjax.files import atomic_write

    return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"), suffix=".png")


def training_panels(n: int, width: float):
    """``(fig, axes)``: ``n`` side-by-side panels for a training curve."""
    return _plt().subplots(1, n, figsize=(width, 3.2))


def finish_training_figure(fig, axes, path: Path, title: str) -> Path:
    """Step axis labels and grids, the title, an atomic PNG; closes the figure."""
    for ax in axes:
        ax.set_xlabel("simulation steps")
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    _plt().close(fig)
    return path


def as_array(values) -> np.ndarray:
    """A JSON list with ``None`` for missing values -> float array with NaN."""
    return np.array([np.nan if v is None else v for v in values], float)


def shortage_histogram(si_by_method: dict[str, np.ndarray], path: Path, title: str) -> Path:
    """Per-segment shortage index histograms (bins of 0.1), one bar group per method (the paper's Fig. edge_hist)."""
    plt = _plt()
    bins = np.linspace(0, 1, 11)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    width = 0.1 / (len(si_by_method) + 1)
    for k, (m, v) in enumerate(si_by_method.items()):
        v = v[np.isfinite(v)]
        h, _ = np.histogram(v, bins=bins)
        ax.bar(bins[:-1] + (k + 0.5) * width, h / max(1, len(v)), width=width, label=f"{m} (mean {v.mean():.3f})")
    ax.set_xlabel("per-segment shortage index (segment time-mean)")
    ax.set_ylabel("share of segments")
    ax.set_title(title, fontsize=9)
    ax.legend()
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=120)
    plt.close(fig)
    return path


def shortage_map(shapes, si_by_method: dict[str, np.ndarray], target: float, path: Path, title: str = "") -> Path:
    """Road network coloured by per-segment shortage index, one panel per method (grey: no vehicle)."""
    from matplotlib.collections import LineCollection

    plt = _plt()
    methods = list(si_by_method)
    fig, axes = plt.subplots(1, len(methods), figsize=(4.6 * len(methods), 4.4))
    axes = np.atleast_1d(axes)
    drawn = [i for i, s in enumerate(shapes) if len(s) >= 2]
    lc = None
    for ax, m in zip(axes, methods):
        vals = si_by_method[m]
        held = [i for i in drawn if np.isfinite(vals[i])]
        empty = [i for i in drawn if not np.isfinite(vals[i])]
        ax.add_collection(LineCollection([shapes[i] for i in empty], colors="0.8", linewidths=0.6))
        lc = LineCollection([shapes[i] for i in held], cmap="RdYlGn_r", linewidths=1.6)
        lc.set_array(vals[held])
        lc.set_clim(0, target)
        ax.add_collection(lc)
        ax.autoscale()
        ax.set_aspect("equal")
        ax.set_axis_off()
        avg = f"{np.nanmean(vals):.3f}" if np.isfinite(vals).any() else "n/a"
        ax.set_title(f"{m}: avg S.I. {avg}\n(grey: no vehicle)", fontsize=9)
    if lc is not None:
        fig.colorbar(lc, ax=list(axes), shrink=0.7, label="shortage index")
    if title:
        fig.suptitle(title, fontsize=9)
    savefig_atomic(fig, path, dpi=120)
    plt.close(fig)
    return path


def grouped_bars(groups: list[str], series: dict[str, tuple[list[float], list[float]]], path: Path, *,
                 ylabel: str, title: str, colours: dict[str, str] | None = None) -> Path:  # fmt: skip
    """Bars with 95 % CI error bars: ``series[name] = (means per group, ci per group)``."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(5, 1.3 * len(groups)), 3.6))
    width = 0.8 / max(1, len(series))
    for k, (name, (means, cis)) in enumerate(series.items()):
        xs = np.arange(len(groups)) + (k - (len(series) - 1) / 2) * width
        ax.bar(xs, means, width=width, yerr=[c if np.isfinite(c) else 0 for c in cis], capsize=2, label=name,
               color=(colours or {}).get(name))  # fmt: skip
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels(groups, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=120)
    plt.close(fig)
    return path
