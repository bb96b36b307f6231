"""How every figure is saved: PNG for reading and PDF for papers, legends outside the data.

Each figure is written twice, ``NAME.png`` at :data:`PNG_DPI` and ``NAME.pdf`` (vector, with no
creation date, so reruns write the same bytes), cropped to its content so legends placed outside the
axes are kept. Each file is drawn into a temporary sibling and renamed, so a kill never leaves a
truncated figure.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Final

from .fileio import replace_atomically

PNG_DPI: Final = 200
"""Resolution of the PNG copies [dots per inch]."""


def pyplot() -> Any:
    """matplotlib.pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | Path) -> Path:
    """Write ``fig`` as ``path`` (PNG) and as the PDF beside it, then close it; returns ``path``."""
    import matplotlib.pyplot as plt

    path = Path(path)
    try:
        for target, options in ((path, {"dpi": PNG_DPI}),
                                (path.with_suffix(".pdf"), {"metadata": {"CreationDate": None}})):
            replace_atomically(target, lambda tmp, options=options: fig.savefig(tmp, bbox_inches="tight",
                                                                                   **options))
    finally:
        plt.close(fig)
    return path


def legend_outside(ax: Any, ncol: int | None = None, **kwargs: Any) -> None:
    """The legend of ``ax`` below its x axis, in up to ``ncol`` columns, where it covers no data."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, -0.16), frameon=False,
                  ncol=ncol or min(len(labels), 3), fontsize=kwargs.pop("fontsize", 8), **kwargs)


def integer_ticks(ax: Any, values) -> None:
    """Integer x ticks that make sense for one point as for many (no 48, 49, 50 around a single 50)."""
    from matplotlib.ticker import MaxNLocator

    values = list(values)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True, nbins=8))
    if len(set(values)) == 1:
        ax.set_xlim(0, values[0] * 1.1 + 1)


def plain_log_ticks(axis) -> None:
    """Tick labels of a log axis as plain numbers (``1.8``, ``20``), not ``1.8×10⁰``.

    Over a decade or more: ticks at 1, 2 and 5 of each decade; within one: a few evenly spaced ones.
    """
    from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter, NullLocator

    lo, hi = sorted(axis.get_view_interval())
    plain = FuncFormatter(lambda v, _: f"{v:g}")
    if lo > 0 and hi / lo < 10:
        axis.set_major_locator(MaxNLocator(nbins=6))
        axis.set_minor_locator(NullLocator())
    else:
        axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(plain)
    axis.set_minor_formatter(NullFormatter())
