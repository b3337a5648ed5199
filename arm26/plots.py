"""Figures of a run (PAPER.md Figs. 3, 4, 7): pure functions that return matplotlib Figures.

Every function takes arrays or trajectories and returns a :class:`matplotlib.figure.Figure` (or
draws into a given ``ax`` and returns its figure). They use the object-oriented API with the Agg
canvas, never pyplot, so they work headless and leave no global state. :func:`save` writes a
figure to a PNG.

* :func:`hand_paths`: hand paths in the x-z plane with the target (the bar, or the point) and the
  start posture (Fig. 3);
* :func:`speed_profiles`: tangential hand speed over time (Fig. 4);
* :func:`stimulations`: the held muscle stimulations as a bar chart;
* :func:`best_so_far`: best-so-far J_total over episodes (Fig. 7);
* :func:`hand_path_panels`: several :func:`hand_paths` panels in one figure (Figs. 3, 5, S1);
* :func:`boxplots`: J_total of every evaluation, one box per run (Fig. 6);
* :func:`measure_bars`: movement measures per cost, with a reference band (Fig. S2).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["hand_paths", "speed_profiles", "stimulations", "best_so_far", "posture", "save",
           "new_figure", "hand_path_panels", "boxplots", "measure_bars", "rest_on_bar"]

#: Size of the single-panel figures [inch].
FIGSIZE = (6.0, 4.5)
DPI = 110


def new_figure(figsize: tuple[float, float] = FIGSIZE) -> tuple[Figure, Axes]:
    """A Figure with an Agg canvas and one Axes (no pyplot)."""
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _axes(ax: Axes | None, figsize: tuple[float, float] = FIGSIZE) -> tuple[Figure, Axes]:
    if ax is None:
        return new_figure(figsize)
    return ax.figure, ax


def save(fig: Figure, path: str | Path, dpi: int = DPI) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix, e.g. .png); returns the path."""
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    return path


def posture(model: Any, q: Sequence[float] | None = None) -> np.ndarray:
    """(x, z) of shoulder, elbow and hand [m] at joint angles ``q`` (default: the start posture),
    by MuJoCo's kinematics of ``model`` (an :class:`arm26.ArmModel`); shape (3, 2)."""
    import mujoco

    m = model.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = model.start_qpos if q is None else np.asarray(q, dtype=float)
    mujoco.mj_kinematics(m, d)
    pts = [d.xanchor[0], d.xanchor[1], d.site_xpos[model.hand_site_id]]
    return np.array([[p[0], p[2]] for p in pts])


def _draw_target(ax: Axes, task: Any) -> None:
    bar_x = getattr(task, "bar_x", None)
    target = getattr(task, "target", None)
    if bar_x is not None:
        ax.axvline(bar_x, color="C2", lw=5, alpha=0.5, label=f"bar (x = {bar_x:.3f} m)")
    elif target is not None:
        ax.plot(*target, marker="*", ms=16, color="C2", ls="none",
                label=f"target ({target[0]:.3f}, {target[1]:.3f}) m")


def hand_paths(trajs: Sequence[Any], task: Any, model: Any, ax: Axes | None = None,
               labels: Sequence[str] | None = None, title: str | None = None) -> Figure:
    """Hand paths (x, z) of ``trajs`` (best first: drawn darkest and on top), the target of
    ``task`` and the start posture of ``model`` (shoulder - elbow - hand), equal axes.

    Args:
        trajs: Trajectories (anything with ``hand`` (n, 2)).
        task: a PointToManifold (the bar is drawn) or PointToPoint (the point), or None.
        model: the ArmModel (start posture); None to omit it.
        labels: one legend entry per path (default: "#1", "#2", ...).
    """
    fig, ax = _axes(ax)
    if model is not None:
        pts = posture(model)
        ax.plot(pts[:, 0], pts[:, 1], "o-", color="0.55", lw=4, ms=6, zorder=1,
                label="start posture")
    if task is not None:
        _draw_target(ax, task)
    n = len(trajs)
    labels = list(labels) if labels is not None else [f"#{i + 1}" for i in range(n)]
    cmap = _colormap()
    for i in reversed(range(n)):
        hand = np.asarray(trajs[i].hand)
        color = cmap(0.15 + 0.65 * i / max(n - 1, 1))
        ax.plot(hand[:, 0], hand[:, 1], color=color, lw=2.2 if i == 0 else 1.4,
                zorder=3 + n - i, label=labels[i])
        ax.plot(*hand[-1], "o", color=color, ms=4, zorder=3 + n - i)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m] (forward)")
    ax.set_ylabel("z [m] (up)")
    ax.set_title(title or "hand paths")
    handles, names = ax.get_legend_handles_labels()
    k = len(handles) - n                     # posture and target first, then #1, #2, ...
    order = list(range(k)) + list(range(len(handles) - 1, k - 1, -1))
    ax.legend([handles[i] for i in order], [names[i] for i in order], loc="best", fontsize=8)
    return fig


def rest_on_bar(model: Any, task: Any, z_range: tuple[float, float], rest_hands: np.ndarray,
                rest_postures: Sequence[Sequence[float]] = (), ax: Axes | None = None,
                title: str | None = None) -> Figure:
    """Where the arm can come to rest on the bar: the bar, the start posture, the reachable
    segment [z_min, z_max] of rest heights, sampled feasible rest hands and (optionally) the
    lowest and highest rest postures."""
    fig, ax = _axes(ax)
    _draw_target(ax, task)
    arm = posture(model)
    ax.plot(arm[:, 0], arm[:, 1], "-o", color="0.3", lw=3, ms=5, label="start posture")
    for k, q in enumerate(rest_postures):
        p = posture(model, q)
        ax.plot(p[:, 0], p[:, 1], "-o", color="C1", lw=2, ms=4, alpha=0.8,
                label="lowest / highest rest posture" if k == 0 else None)
    if len(rest_hands):
        ax.plot(rest_hands[:, 0] + 0.02, rest_hands[:, 1], "<", color="C0", ms=4, alpha=0.7,
                zorder=3, label=f"{len(rest_hands)} sampled feasible rest hands (marks)")
    ax.plot([task.bar_x, task.bar_x], z_range, color="C3", lw=4, solid_capstyle="butt",
            zorder=2, label=f"reachable: z = {z_range[0]:.3f} .. {z_range[1]:.3f} m")
    ax.set(xlabel="x [m]", ylabel="z [m]", aspect="equal",
           title=title or "rest postures on the bar")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncols=2)
    return fig


def _colormap():
    from matplotlib import colormaps

    return colormaps["viridis"]


def speed_profiles(trajs: Sequence[Any], labels: Sequence[str] | None = None,
                   ax: Axes | None = None, title: str | None = None) -> Figure:
    """Tangential hand speed |d(x, z)/dt| over time of each trajectory (Fig. 4); a dashed line
    marks each settle time."""
    fig, ax = _axes(ax)
    labels = list(labels) if labels is not None else [None] * len(trajs)
    for i, (tr, lab) in enumerate(zip(trajs, labels, strict=True)):
        speed = np.hypot(tr.hand_vel[:, 0], tr.hand_vel[:, 1])
        line, = ax.plot(tr.t, speed, color=f"C{i}", lw=1.8, label=lab)
        settle = getattr(tr, "settle_time", None)
        if settle is not None:
            ax.axvline(settle, color=line.get_color(), ls="--", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tangential hand speed [m/s]")
    ax.set_ylim(bottom=0)
    ax.set_title(title or "speed profile")
    if any(lab is not None for lab in labels):
        ax.legend(fontsize=8)
    return fig


def stimulations(u: Sequence[float], muscle_names: Sequence[str], ax: Axes | None = None,
                 title: str | None = None) -> Figure:
    """The held stimulation u in [0, 1] per muscle, as a bar chart with the values written."""
    fig, ax = _axes(ax)
    u = np.asarray(u, dtype=float)
    x = np.arange(u.size)
    bars = ax.bar(x, u, color="C0")
    for b, v in zip(bars, u, strict=True):
        ax.text(b.get_x() + b.get_width() / 2, v + 0.02, f"{v:.2f}", ha="center", fontsize=8)
    ax.set_xticks(x, list(muscle_names))
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("stimulation u")
    ax.set_title(title or "muscle stimulations")
    return fig


def best_so_far(curves: Mapping[str, Sequence[float]] | Sequence[Sequence[float]] | np.ndarray,
                ax: Axes | None = None, title: str | None = None, log: bool = True,
                n_init: int | None = None, label: str = "J_total") -> Figure:
    """Best-so-far J_total (or ``label``: J_opt in a task-mode run) over episodes (Fig. 7).

    ``curves``: one curve (a 1-D array), several (a sequence or a 2-D array: one per row, the
    mean +- standard deviation is drawn when all have the same length and there are several), or
    a mapping label -> curve. ``n_init``: a dotted line where the initial design ends.
    """
    fig, ax = _axes(ax)
    if isinstance(curves, Mapping):
        items = [(str(k), np.asarray(v, dtype=float)) for k, v in curves.items()]
    else:
        arr = [np.asarray(c, dtype=float) for c in (
            [curves] if np.ndim(curves) == 1 else curves)]
        items = [(None, c) for c in arr]
    same = len({c.shape for _, c in items}) == 1
    if len(items) > 1 and same and not isinstance(curves, Mapping):
        stack = np.vstack([c for _, c in items])
        mean, sd = stack.mean(axis=0), stack.std(axis=0)
        k = np.arange(1, mean.size + 1)
        ax.plot(k, mean, color="C0", label=f"mean of {len(items)} runs")
        ax.fill_between(k, mean - sd, mean + sd, color="C0", alpha=0.25, label="+- 1 sd")
    else:
        for i, (name, c) in enumerate(items):  # not ``label``: that is the y axis's quantity
            ax.plot(np.arange(1, c.size + 1), c, color=f"C{i}", label=name, drawstyle="steps-post")
    if n_init:
        ax.axvline(n_init + 0.5, color="0.5", ls=":", lw=1, label="end of initial design")
    if log and all(np.all(c[np.isfinite(c)] > 0) for _, c in items):
        ax.set_yscale("log")
    ax.set_xlabel("episode")
    ax.set_ylabel(f"best {label} so far")
    ax.set_title(title or "best so far")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    return fig


def _grid(n: int, ncols: int, panel: tuple[float, float]) -> tuple[Figure, list[Axes]]:
    """A Figure with n panels on a grid of ``ncols`` columns (no pyplot); unused cells hidden."""
    ncols = max(1, min(ncols, n))
    nrows = -(-n // ncols)
    fig = Figure(figsize=(panel[0] * ncols, panel[1] * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = list(fig.subplots(nrows, ncols, squeeze=False).ravel())
    for ax in axes[n:]:
        ax.set_visible(False)
    return fig, axes[:n]


def hand_path_panels(panels: Sequence[tuple[str, Sequence[Any], Any]], model: Any,
                     ncols: int = 4, title: str | None = None,
                     panel: tuple[float, float] = (4.0, 3.6)) -> Figure:
    """One :func:`hand_paths` panel per ``(title, trajectories, task)`` (Figs. 3, 5, S1: the
    best paths of each cost), sharing the axis limits so that panels compare at a glance."""
    fig, axes = _grid(len(panels), ncols, panel)
    for ax, (name, trajs, task) in zip(axes, panels, strict=True):
        hand_paths(trajs, task, model, ax=ax, title=name)
        if ax.get_legend() is not None and ax is not axes[0]:
            ax.get_legend().remove()                   # one legend (the first panel) is enough
    lims = np.array([ax.get_xlim() + ax.get_ylim() for ax in axes])
    for ax in axes:
        ax.set_xlim(lims[:, 0].min(), lims[:, 1].max())
        ax.set_ylim(lims[:, 2].min(), lims[:, 3].max())
        ax.set_aspect("equal", adjustable="box")      # the shared limits stay as set
    if title:
        fig.suptitle(title)
    return fig


def boxplots(groups: Mapping[str, Sequence[Any]], ax: Axes | None = None,
             title: str | None = None, log: bool = True, ylabel: str = "J_total") -> Figure:
    """Box plots (whiskers at 1.5 IQR, outliers as points) of the values of each run, grouped:
    ``groups`` maps a group name (e.g. "random testing") to its runs' value arrays; each group
    gets its own colour (Fig. 6). ``log``: logarithmic axis when every value is > 0."""
    fig, ax = _axes(ax, (7.0, 4.5))
    data, labels, colors = [], [], []
    for g, (name, runs) in enumerate(groups.items()):
        for k, values in enumerate(runs):
            data.append(np.asarray(values, dtype=float)[np.isfinite(values)])
            labels.append(f"{name} {k + 1}")
            colors.append(f"C{g}")
    box = ax.boxplot(data, whis=1.5, patch_artist=True, showmeans=True,
                     flierprops={"markersize": 2, "alpha": 0.5})
    for patch, c in zip(box["boxes"], colors, strict=True):
        patch.set_facecolor(c)
        patch.set_alpha(0.45)
    ax.set_xticks(np.arange(1, len(labels) + 1), labels, rotation=20, ha="right")
    if log and data and all(d.size and np.all(d > 0) for d in data):
        ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.set_title(title or "every evaluation")
    return fig


def measure_bars(values: Mapping[str, Mapping[str, float]], measures: Sequence[tuple[str, str]],
                 reference: Mapping[str, tuple[float, float]] | None = None,
                 title: str | None = None, ncols: int = 2) -> Figure:
    """One panel per measure, one bar per cost (Fig. S2). ``values``: cost -> {measure: value};
    ``measures``: (key, axis label) pairs; ``reference``: measure -> (mean, sd) of recorded
    movements, drawn as a line with a +-1 sd band (the bars' distance from it is the error)."""
    fig, axes = _grid(len(measures), ncols, (5.0, 3.2))
    names = list(values)
    x = np.arange(len(names))
    for ax, (key, label) in zip(axes, measures, strict=True):
        v = np.array([values[n].get(key, np.nan) for n in names], dtype=float)
        ax.bar(x, np.nan_to_num(v), color="C0")
        if reference is not None and key in reference:
            mean, sd = reference[key]
            ax.axhline(mean, color="C3", lw=1.5, label="recorded mean +- sd")
            ax.axhspan(mean - sd, mean + sd, color="C3", alpha=0.15)
            ax.legend(fontsize=8)
        ax.axhline(0.0, color="0.4", lw=0.8)
        ax.set_xticks(x, names)
        ax.set_ylabel(label)
    if title:
        fig.suptitle(title)
    return fig
