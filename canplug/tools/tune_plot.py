"""The picture of a tune (``canplug tune --plot``): every step on the
rate/delay plane, stable or not and why, the edges and the recommendation,
drawn with matplotlib's Agg backend (the ``plot`` extra)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from canplug.tools.plot import require_matplotlib

if TYPE_CHECKING:
    from canplug.tools.tune import TuneResult

__all__ = ["plot_result", "require_tune_plot"]


def _fmt(value: float) -> str:
    return f"{value:g}"


def require_tune_plot() -> None:
    """Raise :class:`ImportError` naming the extra when ``--plot`` cannot
    draw (matplotlib missing)."""
    require_matplotlib("--plot")


def plot_result(result: TuneResult, out: str | Path) -> None:
    """Draw the explored steps (delay against rate: green stable, red
    unstable, the marker says the phase), the stable region (with a grid, its
    cells; without, the hull of the stable steps), the two edges and the
    recommendation, to ``out`` (PNG or any format matplotlib writes), with
    matplotlib's Agg backend (no display)."""
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Rectangle

    green, red, blue = "#2ca02c", "#d62728", "#1f77b4"
    fig = Figure(figsize=(8.0, 4.8), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    steps = [s for s in result.steps if not s.interrupted and not s.retried
             and "budget" not in s.failed]
    rec = result.recommendation
    verdicts = {(s.rate_hz, s.delay_us): s.stable for s in result.steps
                if not s.interrupted and not s.retried}
    region = "stable region"
    if result.grid:
        delays = sorted({d for _, d in result.grid})
        rates = sorted({r for r, _ in result.grid})
        for rate, delay in result.grid:
            x0, x1 = _cell(delays, delay, geometric=False)
            y0, y1 = _cell(rates, rate, geometric=True)
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, linewidth=0, alpha=0.13,
                                   facecolor=green if verdicts.get((rate, delay)) else red))
        region = "stable region (grid cells)"
    else:
        hull = _hull([(s.delay_us, math.log10(s.rate_hz)) for s in steps if s.stable])
        if len(hull) >= 3:
            ax.fill([x for x, _ in hull], [10**y for _, y in hull], color=green, alpha=0.13,
                    linewidth=0)
        region = "stable region (hull of the stable steps)"
    markers = {"verify": "s", "delay": "o", "rate": "^", "confirm": "D", "grid": "."}
    for phase, marker in markers.items():
        for stable in (True, False):
            chosen = [s for s in steps if s.phase == phase and s.stable == stable]
            if chosen:
                ax.scatter([s.delay_us for s in chosen], [s.rate_hz for s in chosen],
                           marker=marker, s=90 if phase == "grid" else 55, zorder=3,
                           color=green if stable else red)
    handles: list[Any] = [Patch(facecolor=green, alpha=0.3, label=region),
                          Line2D([], [], color=green, marker="o", linestyle="", label="stable"),
                          Line2D([], [], color=red, marker="o", linestyle="", label="unstable")]
    handles += [Line2D([], [], color="gray", marker=m, linestyle="", label=phase)
                for phase, m in markers.items() if any(s.phase == phase for s in steps)]
    if rec is not None:
        if rec.delay_edge_found:
            ax.axvline(rec.delay_edge_us, color=green, linestyle="--", linewidth=1)
            handles.append(Line2D([], [], color=green, linestyle="--",
                                  label=f"delay edge {_fmt(rec.delay_edge_us)} µs"))
        if "max_rate" not in rec.rate_limited_by:
            ax.axhline(rec.rate_edge_hz, color=green, linestyle=":", linewidth=1)
            handles.append(Line2D([], [], color=green, linestyle=":",
                                  label=f"rate edge {_fmt(rec.rate_edge_hz)} Hz"))
        ax.scatter([rec.delay_us], [rec.rate_hz], marker="*", s=280, color=blue, zorder=4,
                   edgecolor="black")
        handles.append(Line2D([], [], color=blue, marker="*", markersize=13, linestyle="",
                              markeredgecolor="black",
                              label=f"recommended {_fmt(rec.rate_hz)} Hz, {_fmt(rec.delay_us)} µs"))
    ax.set_xlabel("tx.inter_frame_delay_us (µs)")
    ax.set_ylabel(f"{'command' if rec is not None and rec.devices else 'loop'} rate (Hz)")
    if steps:
        ax.set_yscale("log")
    ax.set_title(f"canplug tune {Path(result.config).name}"
                 + (" (simulated time)" if result.fake_clock else ""))
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(handles=handles, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(str(out))


def _cell(values: list[float], value: float, *, geometric: bool) -> tuple[float, float]:
    """The span around ``value``, one of the sorted grid ``values``: halfway
    (geometrically for rates) to its neighbours, as far out at the ends."""
    i = values.index(value)

    def mid(a: float, b: float) -> float:
        return math.sqrt(a * b) if geometric and a > 0 else (a + b) / 2

    if len(values) == 1:
        return (value / 1.1, value * 1.1) if geometric else (value - 1, value + 1)
    low = mid(values[i - 1], value) if i else None
    high = mid(value, values[i + 1]) if i + 1 < len(values) else None
    if low is None:
        assert high is not None
        low = value * value / high if geometric else 2 * value - high
    if high is None:
        high = value * value / low if geometric else 2 * value - low
    return low, high


def _hull(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The convex hull of ``points``, counter-clockwise (Andrew's monotone chain)."""
    pts = sorted(set(points))
    if len(pts) < 3:
        return pts

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return lower[:-1] + upper[:-1]
