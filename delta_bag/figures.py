"""The paper's figures from recorded runs, as PNG files (matplotlib, Agg backend).

Per scenario (one figure holds every law of the scenario, so they compare on one axis):

* ``tracking_error_<scenario>.png``: ``e = q_d - q`` of each joint (Figs. 4 and 6);
* ``control_torque_<scenario>.png``: the control torque of each joint (Figs. 5 and 7);
* ``plate_path_<scenario>.png``: desired and actual plate path in 3-D (Fig. 3);
* ``chattering_<scenario>.png``: total variation of the torque per second, per law and
  joint (bars), and over time in a sliding window (the limitation the paper names but
  does not measure).

Curves longer than :data:`MAX_POINTS` are thinned for drawing only (min/max per bucket,
so spikes stay visible); the metrics always use every sample. Fixed layouts and legend
places (no layout engine, no ``loc="best"``) keep the four figures of a 60 s run near
half a second of CPU. No rclpy import here.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from delta_bag.analysis import CHATTER_WINDOW_S, RunResult, ScenarioTable, chattering_curve

#: Points per drawn curve at most (the figures stay fast and small).
MAX_POINTS = 2000
DPI = 110


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "run"


def thin(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, ...]:
    """At most ``max_points`` points of a 1-D curve ``(t, y)``, keeping each bucket's
    minimum and maximum."""
    n = t.shape[0]
    if n <= max_points:
        return t, y
    buckets = max_points // 2
    edges = np.linspace(0, n, buckets + 1).astype(np.int64)
    size = int(np.min(np.diff(edges)))
    idx = edges[:-1, None] + np.arange(size)[None, :]
    segment = y[idx]
    lo = np.argmin(segment, axis=1)
    hi = np.argmax(segment, axis=1)
    picks = np.sort(np.concatenate([edges[:-1] + lo, edges[:-1] + hi]))
    return t[picks], y[picks]


def _title(table: ScenarioTable, what: str) -> str:
    laws = ", ".join(r.label for r in table.runs)
    return f"{table.scenario}: {what} ({laws})"


def _per_joint_figure(table: ScenarioTable, what: str, unit: str, series: list[tuple[
        RunResult, np.ndarray, np.ndarray]], path: Path) -> Path:
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    fig.subplots_adjust(left=0.1, right=0.97, top=0.93, bottom=0.07, hspace=0.12)
    for j, ax in enumerate(axes):
        for run, t, values in series:
            tt, yy = thin(t, values[:, j])
            ax.plot(tt, yy, linewidth=0.8, label=run.label)
        ax.set_ylabel(f"joint {j + 1} ({unit})")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(_title(table, what))
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def tracking_error_figure(table: ScenarioTable, out: Path) -> Path:
    """Figs. 4 and 6: tracking error of each joint, every law on one axis."""
    series = [(r, r.series.seconds(r.series.stamps_ns), r.series.error) for r in table.runs]
    return _per_joint_figure(table, "tracking error e = q_d - q", "rad", series,
                             out / f"tracking_error_{_slug(table.scenario)}.png")


def torque_figure(table: ScenarioTable, out: Path) -> Path | None:
    """Figs. 5 and 7: control torque of each joint, every law on one axis."""
    series = [(r, r.series.seconds(r.series.torque_stamps_ns), r.series.torque)
              for r in table.runs if r.series.torque is not None]
    if not series:
        return None
    return _per_joint_figure(table, "control torque", "N·m", series,
                             out / f"control_torque_{_slug(table.scenario)}.png")


def plate_path_figure(table: ScenarioTable, out: Path) -> Path | None:
    """Fig. 3: desired and actual plate path in 3-D (mm)."""
    runs = [r for r in table.runs if r.series.plate is not None]
    if not runs:
        return None
    fig = plt.figure(figsize=(8, 7))
    fig.subplots_adjust(left=0.02, right=0.95, top=0.93, bottom=0.04)
    ax = fig.add_subplot(projection="3d")
    ref = next((r.series.plate_ref for r in table.runs if r.series.plate_ref is not None), None)
    if ref is not None:
        xyz = ref[::max(1, ref.shape[0] // MAX_POINTS)] * 1e3
        ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], "k--", linewidth=1.2, label="desired")
    for r in runs:
        plate = r.series.plate
        assert plate is not None
        step = max(1, plate.shape[0] // MAX_POINTS)
        xyz = plate[::step] * 1e3
        ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], linewidth=0.9, label=f"actual, {r.label}")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.legend(loc="upper left", fontsize="small")
    ax.set_title(_title(table, "plate path, desired and actual"))
    path = out / f"plate_path_{_slug(table.scenario)}.png"
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def chattering_figure(table: ScenarioTable, out: Path) -> Path | None:
    """Total variation of the torque per second: bars per law and joint, and its sliding
    :data:`CHATTER_WINDOW_S` window over time for each joint."""
    runs = [r for r in table.runs if r.chattering is not None]
    if not runs:
        return None
    fig, axes = plt.subplots(4, 1, figsize=(9, 10),
                             gridspec_kw={"height_ratios": [1.2, 1, 1, 1]})
    fig.subplots_adjust(left=0.1, right=0.97, top=0.93, bottom=0.06, hspace=0.35)
    width = 0.8 / len(runs)
    joints = np.arange(3)
    for i, r in enumerate(runs):
        assert r.chattering is not None
        axes[0].bar(joints + (i - (len(runs) - 1) / 2) * width, r.chattering, width,
                    label=r.label)
    axes[0].set_xticks(joints, [f"joint {j + 1}" for j in joints])
    axes[0].set_ylabel("total variation (N·m/s)")
    axes[0].legend(fontsize="small")
    axes[0].grid(True, axis="y", alpha=0.3)
    axes[0].set_title("whole run")
    for r in runs:
        curve = chattering_curve(r)
        if curve is None:
            continue
        t, rate = curve
        for j in range(3):
            tt, yy = thin(t, rate[:, j])
            axes[j + 1].plot(tt, yy, linewidth=0.8, label=r.label)
    for j in range(3):
        ax = axes[j + 1]
        ax.set_ylabel(f"joint {j + 1} (N·m/s)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    axes[1].set_title(f"over time, sliding {CHATTER_WINDOW_S * 1e3:.0f} ms window")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(_title(table, "chattering, total variation of the control torque per second"))
    path = out / f"chattering_{_slug(table.scenario)}.png"
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def write_figures(tables: Sequence[ScenarioTable], out: str | os.PathLike[str]) -> list[Path]:
    """Every figure of every scenario into folder ``out``; the files written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for table in tables:
        for make in (tracking_error_figure, torque_figure, plate_path_figure,
                     chattering_figure):
            path = make(table, out)
            if path is not None:
                written.append(path)
    return written
