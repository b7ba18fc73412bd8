"""Figures on their own Agg canvas, written atomically as PNG: pyplot and matplotlib's global
backend stay untouched (every plot module of the project draws through these two)."""
from __future__ import annotations

from pathlib import Path

from .atomic import atomic_path

DPI = 110


def new_figure(size: tuple[float, float], constrained: bool = True):
    """A ``matplotlib.figure.Figure`` of ``size`` inches with an Agg canvas attached."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=DPI, layout="constrained" if constrained else None)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig, path: str | Path, tight: bool = False) -> Path:
    """Write ``fig`` to ``path`` as PNG, atomically; returns the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=DPI, format="png", **({"bbox_inches": "tight"} if tight else {}))
    return path
