"""PNG plots of a run (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import Circle

Vec3 = tuple[float, float, float]
Obstacles = Sequence[tuple[Vec3, float]]


def _legend(ax: Any) -> None:
    """A legend, if anything is labelled (a run stopped before any flight has nothing to label)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)


def _sphere(ax: object, center: Vec3, radius: float) -> None:
    import numpy as np

    u, v = np.mgrid[0:2 * math.pi:24j, 0:math.pi:12j]
    ax.plot_surface(center[0] + radius * np.cos(u) * np.sin(v),  # type: ignore[attr-defined]
                    center[1] + radius * np.sin(u) * np.sin(v),
                    center[2] + radius * np.cos(v), color="tab:red", alpha=0.4, linewidth=0)


def trajectory_plots(out: Path, tracks: Mapping[str, Sequence[Vec3]], obstacles: Obstacles,
                     reference: Sequence[Vec3] = (), marks: Mapping[str, Sequence[Vec3]] | None = None,
                     waypoints: Sequence[Vec3] = (), title: str = "") -> list[Path]:
    """3-D and top-down trajectories with obstacles (and the reference, waypoints and marked points)."""
    paths = []
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    if reference:
        ax.plot(*zip(*reference, strict=True), "k--", lw=0.8, label="reference")
    for name, pts in tracks.items():
        if pts:
            ax.plot(*zip(*pts, strict=True), lw=1.2, label=name)
    for c, r in obstacles:
        _sphere(ax, c, r)
    if waypoints:
        ax.scatter(*zip(*waypoints, strict=True), marker="x", color="k", label="waypoints")
    for name, pts in (marks or {}).items():
        if pts:
            ax.scatter(*zip(*pts, strict=True), marker="o", s=30, label=name)
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_zlabel("z up [m]")
    ax.set_title(title)
    _legend(ax)
    paths.append(out / "trajectory_3d.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax2 = plt.subplots(figsize=(7, 6))
    if reference:
        ax2.plot([p[0] for p in reference], [p[1] for p in reference], "k--", lw=0.8, label="reference")
    for name, pts in tracks.items():
        if pts:
            ax2.plot([p[0] for p in pts], [p[1] for p in pts], lw=1.2, label=name)
    for c, r in obstacles:
        ax2.add_patch(Circle((c[0], c[1]), r, color="tab:red", alpha=0.5))
    if waypoints:
        ax2.scatter([p[0] for p in waypoints], [p[1] for p in waypoints], marker="x", color="k", label="waypoints")
    for name, pts in (marks or {}).items():
        if pts:
            ax2.scatter([p[0] for p in pts], [p[1] for p in pts], marker="o", s=30, label=name)
    ax2.set_aspect("equal")
    ax2.set_xlabel("x east [m]")
    ax2.set_ylabel("y north [m]")
    ax2.set_title(f"{title} (top view)")
    ax2.grid(True, alpha=0.3)
    ax2.legend(fontsize=7)
    paths.append(out / "trajectory_top.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def time_plot(path: Path, series: Mapping[str, tuple[Sequence[float], Sequence[float]]], ylabel: str, title: str,
              log_y: bool = False, hlines: Sequence[tuple[float, str]] = (),
              vlines: Sequence[tuple[float, str]] = ()) -> Path:
    fig, ax = plt.subplots(figsize=(8, 4))
    for name, (t, y) in series.items():
        ax.plot(t, y, lw=1.0, label=name)
    for level, label in hlines:
        ax.axhline(level, color="gray", ls=":", lw=0.8, label=label)
    for moment, label in vlines:
        ax.axvline(moment, color="tab:red", ls="--", lw=0.8, label=label)
    if log_y:
        ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    _legend(ax)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def assignment_plot(path: Path, starts: Mapping[str, Vec3], routes: Mapping[str, Sequence[Vec3]],
                    waypoints: Mapping[int, Vec3], obstacles: Obstacles, title: str) -> Path:
    """Top view of an assignment: each drone's expected route from its start through its waypoints."""
    fig, ax = plt.subplots(figsize=(7, 6))
    for c, r in obstacles:
        ax.add_patch(Circle((c[0], c[1]), r, color="tab:red", alpha=0.5))
    for name, route in routes.items():
        start = starts[name]
        xs = [start[0], *(p[0] for p in route)]
        ys = [start[1], *(p[1] for p in route)]
        (line,) = ax.plot(xs, ys, "--", lw=1.2, marker=">", markevery=[0], label=name)
        ax.scatter([start[0]], [start[1]], marker="s", color=line.get_color())
    for wid, p in waypoints.items():
        ax.scatter([p[0]], [p[1]], marker="x", color="k")
        ax.annotate(str(wid), (p[0], p[1]), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    _legend(ax)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
