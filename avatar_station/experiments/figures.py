"""The sweeps' figures in the paper's style, as PNG (matplotlib, offscreen ``Agg``).

- ``shift_<object>.png``: updates to success against the shift, one panel per axis (x, y, yaw), a box
  per learner at every shift with the runs on top; a run with no success within the cap is a red ``×``
  above the cap line, a grasp out of the arm's reach a grey ``▲`` (not learned).
- ``uncertainty.png``: updates to success against the perception error, a box per goal exploration.
- ``curve.png``: the noise-free policy's cost at every update, per learner: the median over seeds and the
  band between the lowest and highest seed (the paper's learning-cost figure).
- ``wall_time.png``: learning wall time of every successful adaptation beside the ``moon`` link's one-way
  delay.
- :func:`grasp_figure`: rows of grasp strips with captions (``mmt-experiment --render``).

Every function takes typed rows (:func:`~avatar_station.experiments.results.typed`) and a path, and
returns the path written (or ``None`` when there is nothing to draw). Figures are small (≈100 dpi).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter, MaxNLocator, NullFormatter

from common.render import STRIP_MOMENTS
from common.vocabulary import LEARNERS

Row = dict[str, Any]
AXIS_NAMES = {"x": "shift in x (cm)", "y": "shift in y (cm)", "yaw": "rotation about z (°)"}
DPI = 100
GRASP_DPI = 80  # grasp strips are photos: keep the committed PNGs small


def shift_value(row: Row) -> float:
    """The row's shift in the unit it is plotted in (cm, or degrees for yaw)."""
    return round(math.degrees(row["shift"]), 1) if row["axis"] == "yaw" else round(100 * row["shift"], 1)


def learner_label(name: str) -> str:
    """How figures and reports write a learner (its registered label; the name if it is not registered)."""
    entry = LEARNERS.get(name)
    return name if entry is None else entry.label


def learner_color(name: str) -> str:
    """A learner's colour in figures (black if it is not registered)."""
    entry = LEARNERS.get(name)
    return "k" if entry is None else entry.color


def learner_order(names: Iterable[str]) -> list[str]:
    """``names`` in registration order (unregistered ones last, by name)."""
    order = LEARNERS.names()
    return sorted(set(names), key=lambda n: (order.index(n), "") if n in order else (len(order), n))


def _learners(rows: Sequence[Row]) -> list[str]:
    return learner_order(r["learner"] for r in rows)


def _box_group(
    ax: Any,
    groups: dict[tuple[float, str], list[Row]],
    xs: Sequence[float],
    series: Sequence[str],
    colors: dict[str, str],
    cap: int,
) -> None:
    """Boxes of updates to success at each x for every series, failures and out-of-reach runs marked."""
    n = len(series)
    width = 0.8 / max(n, 1)
    rng = np.random.default_rng(0)
    for i, x in enumerate(xs):
        for j, name in enumerate(series):
            pos = i - 0.4 + width * (j + 0.5)
            runs = groups.get((x, name), [])
            solved = [r["updates"] for r in runs if r["success"]]
            failed = [r for r in runs if r["status"] == "not_within_cap"]
            unreachable = [r for r in runs if r["status"] == "unreachable"]
            color = colors[name]
            if solved:
                ax.boxplot(
                    [solved],
                    positions=[pos],
                    widths=width * 0.8,
                    patch_artist=True,
                    manage_ticks=False,
                    showfliers=False,
                    boxprops={"facecolor": color, "alpha": 0.35, "edgecolor": color},
                    medianprops={"color": color, "linewidth": 2},
                    whiskerprops={"color": color},
                    capprops={"color": color},
                )
                jitter = rng.uniform(-0.25, 0.25, len(solved)) * width
                ax.plot(pos + jitter, solved, "o", ms=3, color=color, alpha=0.8)
            if failed:
                jitter = rng.uniform(-0.25, 0.25, len(failed)) * width
                ax.plot(pos + jitter, [cap * 1.08] * len(failed), "x", ms=6, color="#d62728")
            if unreachable:
                ax.plot([pos], [cap * 1.08], "^", ms=6, color="#7f7f7f")
    ax.axhline(cap, color="#d62728", lw=0.8, ls="--")
    ax.set_xticks(range(len(xs)))
    ax.set_xticklabels([f"{x:g}" for x in xs])
    ax.set_ylim(-1, cap * 1.15)
    ax.grid(axis="y", alpha=0.3)


def _legend(series: Sequence[str], names: dict[str, str], colors: dict[str, str], cap: int) -> list[Any]:
    handles = [
        Line2D([], [], color=colors[s], marker="s", ls="", ms=8, label=names.get(s, s)) for s in series
    ]
    handles.append(Line2D([], [], color="#d62728", marker="x", ls="", label=f"no success within {cap}"))
    handles.append(Line2D([], [], color="#7f7f7f", marker="^", ls="", label="out of reach (not learned)"))
    return handles


def shift_figure(rows: Sequence[Row], target: str, path: Path) -> Path | None:
    """``shift_<object>.png`` (module docstring)."""
    mine = [r for r in rows if r["sweep"] == "shift" and r["object"] == target]
    if not mine:
        return None
    axes = [a for a in ("x", "y", "yaw") if any(r["axis"] == a for r in mine)]
    learners = _learners(mine)
    cap = max(r["cap"] for r in mine)
    width = max(4.2 * len(axes), 6.4)
    fig, panels = plt.subplots(1, len(axes), figsize=(width, 3.6), dpi=DPI, squeeze=False)
    for ax, axis in zip(panels[0], axes, strict=True):
        groups: dict[tuple[float, str], list[Row]] = defaultdict(list)
        for r in mine:
            if r["axis"] == axis:
                groups[(shift_value(r), r["learner"])].append(r)
        xs = sorted({x for x, _ in groups})
        colors = {n: learner_color(n) for n in learners}
        _box_group(ax, groups, xs, learners, colors, cap)
        ax.set_xlabel(AXIS_NAMES[axis])
        ax.set_ylabel("updates to success")
    scene = mine[0]["scene"]
    fig.suptitle(f"{target} moved during the delay ({scene} scene)", fontsize=11)
    fig.legend(
        handles=_legend(learners, {n: learner_label(n) for n in learners}, colors, cap),
        loc="lower center",
        ncol=len(learners) + 2,
        fontsize=8,
        frameon=False,
    )
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    return _save(fig, path)


def uncertainty_figure(rows: Sequence[Row], path: Path) -> Path | None:
    """``uncertainty.png`` (module docstring)."""
    mine = [r for r in rows if r["sweep"] == "uncertainty"]
    if not mine:
        return None
    stds = sorted({r["goal_std"] for r in mine})
    series = [f"{100 * s:g}" for s in stds]
    palette = plt.get_cmap("viridis")
    colors = {
        name: matplotlib.colors.to_hex(palette(0.15 + 0.7 * i / max(len(series) - 1, 1)))
        for i, name in enumerate(series)
    }
    groups: dict[tuple[float, str], list[Row]] = defaultdict(list)
    for r in mine:
        groups[(round(100 * r["error"], 1), f"{100 * r['goal_std']:g}")].append(r)
    xs = sorted({x for x, _ in groups})
    cap = max(r["cap"] for r in mine)
    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=DPI)
    _box_group(ax, groups, xs, series, colors, cap)
    ax.set_xlabel("perception error (cm)")
    ax.set_ylabel("updates to success")
    ax.set_title(f"PI² shape + goal learning under perception error ({mine[0]['scene']} scene)", fontsize=11)
    names = {s: f"goal exploration {s} cm" for s in series}
    handles = _legend(series, names, colors, cap)[:-1]
    ax.legend(handles=handles, fontsize=8, loc="upper left")
    fig.tight_layout()
    return _save(fig, path)


def curve_figure(rows: Sequence[Row], path: Path) -> Path | None:
    """``curve.png`` (module docstring)."""
    mine = [r for r in rows if r["sweep"] == "curve" and r["costs"]]
    if not mine:
        return None
    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=DPI)
    for learner in _learners(mine):
        curves = [r["costs"] for r in mine if r["learner"] == learner]
        n = min(len(c) for c in curves)
        a = np.array([c[:n] for c in curves])
        x = np.arange(n)
        color = learner_color(learner)
        ax.plot(
            x,
            np.median(a, axis=0),
            color=color,
            lw=2,
            label=f"{learner_label(learner)} (median of {len(a)})",
        )
        ax.fill_between(x, a.min(axis=0), a.max(axis=0), color=color, alpha=0.18, lw=0)
    r0 = mine[0]
    ax.set_yscale("log")
    ax.set_xlabel("update")
    ax.set_ylabel("cost of the noise-free policy")
    ax.set_title(
        f"learning cost: {r0['object']} moved {r0['axis']} {shift_value(r0):+g} cm ({r0['scene']} scene)",
        fontsize=11,
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def wall_time_figure(rows: Sequence[Row], delay: float, path: Path) -> Path | None:
    """``wall_time.png`` (module docstring)."""
    learned = [r for r in rows if r["sweep"] != "curve" and r["status"] == "learned"]
    if not learned:
        return None
    groups = defaultdict(list)
    for r in learned:
        groups[(r["sweep"], r["updates"])].append(r["wall_time"])
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=DPI)
    for sweep, marker in (("shift", "o"), ("uncertainty", "s")):
        pts = [(u, t) for (s, u), ts in groups.items() if s == sweep for t in ts]
        if pts:
            u, t = zip(*pts, strict=True)
            ax.plot(u, t, marker, ls="", alpha=0.6, label=f"{sweep} sweep")
    ax.axhline(delay, color="#d62728", ls="--", label=f"moon one-way delay ({delay:g} s)")
    ax.axhline(2 * delay, color="#d62728", ls=":", label=f"moon round trip ({2 * delay:g} s)")
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("updates to success")
    ax.set_ylabel("learning wall time (s)")
    ax.set_title("learning wall time per successful adaptation", fontsize=11)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def grasp_figure(
    strips: Sequence[tuple[str, np.ndarray]],
    title: str,
    path: Path,
    moments: Sequence[str] = STRIP_MOMENTS,
) -> Path:
    """Grasp strips (:func:`common.render.grasp_strip`), one row each with its caption, the ``moments`` of
    the strip named above the first row (a task's strip names its own: ``common.render.task_strip``)."""
    n = len(strips)
    height, width = strips[0][1].shape[:2]
    fig_w = 13.0
    fig, axes = plt.subplots(
        n, 1, figsize=(fig_w, n * fig_w * height / width + 0.5 * n + 0.3), dpi=GRASP_DPI, squeeze=False
    )
    for i, (ax, (caption, pixels)) in enumerate(zip(axes[:, 0], strips, strict=True)):
        ax.imshow(pixels)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(caption, fontsize=9, loc="left")
        if i == 0:
            frame = pixels.shape[1] / len(moments)
            for k, moment in enumerate(moments):
                ax.text(frame * (k + 0.5), 12, moment, color="white", ha="center", va="top", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path, dpi=GRASP_DPI)


def _save(fig: Any, path: Path, dpi: int = DPI) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
