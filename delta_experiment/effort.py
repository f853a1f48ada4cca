"""Matched effort: does TDCFOS win at equal control activity? (headless, no ROS)

Equal gains are not equal effort. ``k_d`` is in 1/s for TDCIOS and in s^(λ-1) for TDCFOS,
whose ``k_d D^{1+λ}`` has about ``h^{-λ} ≈ 2`` times the gain of ``k_d d/dt`` near the
sampling rate (docs/control.md). This study sweeps one gain of each law and compares them
where their effort matches:

* **sweep**: ``k_d`` of TDCFOS and TDCIOS over ``effort.k_d`` of config/experiment.yaml,
  and ``λ`` of TDCFOS over ``effort.lambda_order``; every point over ``effort.seeds`` seeds
  (encoder noise and initial offset as in :mod:`delta_experiment.statistics`). Each point
  gives the RMSE norm and the torque's total variation (TV, the chattering metric of
  :func:`delta_control.metrics.chattering_total_variation`, mean over the joints); the
  Pareto front is the set of points no other point beats on both.
* **matched TV**: TDCIOS's ``k_d`` is searched (secant steps on log k_d) until its mean TV
  is within ``effort.match_tolerance`` of TDCFOS's at Table 2 gains; both are then compared.
* **equal stability margin**: with an ideal drive (no current or voltage limit, so an
  unstable loop runs away instead of saturating, as the M̄ study does), the ``k_d``
  multiplier at which each law's loop diverges is found by bisection. TDCIOS is then run at
  the same fraction of its critical ``k_d`` as TDCFOS's Table 2 ``k_d`` is of its own.

``delta_experiment --effort`` runs it, prints the tables and writes the run folder
(``effort.json``, ``effort.md``, ``pareto_<scenario>.png``).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from delta_common import config as shared_config
from delta_experiment.statistics import (
    EpisodeOutcome,
    EpisodeTask,
    Interval,
    StatisticsSettings,
    bootstrap_mean,
    bootstrap_reduction,
    run_tasks,
)

__all__ = [
    "IDEAL_DRIVE",
    "EffortConfigError",
    "EffortSettings",
    "Point",
    "bisect_boundary",
    "match_by_secant",
    "pareto_front",
    "run_effort_study",
]

#: Robot overrides of the ideal drive (the M̄ study's): nothing clamps the torque.
IDEAL_DRIVE: dict[str, float] = {"motor.peak_current": 1e6, "motor.supply_voltage": 1e7}
#: A run whose true error exceeds this (rad) on some joint counts as diverged.
DIVERGED_ERROR = 0.05
TABLE2_K_D = 1800.474


class EffortConfigError(ValueError):
    """A setting of section ``effort`` of config/experiment.yaml is bad."""


@dataclass(frozen=True)
class EffortSettings:
    """Section ``effort`` of ``config/experiment.yaml`` plus the statistics' noise."""

    k_d: tuple[float, ...]
    lambda_order: tuple[float, ...]
    seeds: int
    match_tolerance: float
    statistics: StatisticsSettings
    margin_range: tuple[float, float] = (1.0, 64.0)
    margin_steps: int = 6
    max_steps: int | None = None

    @classmethod
    def from_config(cls, path: str | os.PathLike[str] | None = None,
                    **changes: Any) -> EffortSettings:
        data = shared_config.load_yaml(path or shared_config.config_path("experiment"))
        section = {**(data.get("effort") or {}), **changes}

        def grid(key: str, low: float, high: float) -> tuple[float, ...]:
            values = section.get(key)
            if (not isinstance(values, list) or not values
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                               and low < v < high for v in values)):
                raise EffortConfigError(f"effort.{key}: a list of numbers in ({low}, {high}) "
                                        f"needed, got {values!r}")
            return tuple(sorted(float(v) for v in values))

        seeds = section.get("seeds")
        if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 2:
            raise EffortConfigError(f"effort.seeds: an integer >= 2 needed, got {seeds!r}")
        tolerance = section.get("match_tolerance")
        if (isinstance(tolerance, bool) or not isinstance(tolerance, (int, float))
                or not 0.0 < tolerance < 0.5):
            raise EffortConfigError(f"effort.match_tolerance: a number in (0, 0.5) needed, "
                                    f"got {tolerance!r}")
        k_d = grid("k_d", 0.0, 1e7)
        if not any(math.isclose(v, TABLE2_K_D) for v in k_d):
            k_d = tuple(sorted((*k_d, TABLE2_K_D)))
        return cls(k_d=k_d, lambda_order=grid("lambda_order", 0.0, 1.0), seeds=seeds,
                   match_tolerance=float(tolerance),
                   statistics=StatisticsSettings.from_config(path),
                   max_steps=changes.get("max_steps"))


@dataclass
class Point:
    """One law at one gain setting over the seeds."""

    label: str
    scenario: str
    k_d: float
    lambda_order: float | None
    runs: list[EpisodeOutcome] = field(default_factory=list)
    role: str = "sweep"

    def values(self, metric: str) -> list[float]:
        return [float(getattr(o, metric)) for o in self.runs]

    def mean(self, metric: str) -> float:
        return float(np.mean(self.values(metric)))

    def interval(self, metric: str, settings: StatisticsSettings) -> Interval:
        return bootstrap_mean(self.values(metric), settings.bootstrap_resamples,
                              settings.confidence)

    @property
    def fault(self) -> str:
        return next((o.fault for o in self.runs if o.fault), "")

    def to_json(self) -> dict[str, Any]:
        return {"law": self.label, "scenario": self.scenario, "k_d": self.k_d,
                "lambda_order": self.lambda_order, "role": self.role,
                "rmse_norm": self.values("rmse_norm"), "mae_max": self.values("mae_max"),
                "torque_variation": self.values("torque_variation"),
                "torque_peak": self.values("torque_peak"), "fault": self.fault}


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points ``(cost, error)`` that no other point beats on both (lower is
    better for both), sorted by cost."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front: list[int] = []
    best = math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def match_by_secant(evaluate: Callable[[float], float], target: float, x0: float, x1: float,
                    tolerance: float, iterations: int = 6) -> tuple[float, float, int]:
    """Find ``x > 0`` with ``|evaluate(x)/target - 1| <= tolerance`` by secant steps on
    ``(log x, log evaluate)``; returns ``(x, value, evaluations)`` of the best try."""
    xs = [x0, x1]
    ys = [evaluate(x0), evaluate(x1)]
    count = 2
    for _ in range(iterations):
        best = min(range(len(xs)), key=lambda i: abs(ys[i] / target - 1.0))
        if abs(ys[best] / target - 1.0) <= tolerance:
            return xs[best], ys[best], count
        (xa, ya), (xb, yb) = sorted(zip(xs, ys, strict=True),
                                    key=lambda p: abs(p[1] / target - 1.0))[:2]
        slope = (math.log(yb) - math.log(ya)) / (math.log(xb) - math.log(xa) or 1e-12)
        if not math.isfinite(slope) or abs(slope) < 1e-6:
            slope = 1.0
        x_new = math.exp(math.log(xa) + (math.log(target) - math.log(ya)) / slope)
        x_new = min(max(x_new, xa / 4.0), xa * 4.0)
        xs.append(x_new)
        ys.append(evaluate(x_new))
        count += 1
    best = min(range(len(xs)), key=lambda i: abs(ys[i] / target - 1.0))
    return xs[best], ys[best], count


def bisect_boundary(stable: Callable[[float], bool], low: float, high: float,
                    steps: int) -> tuple[float, float]:
    """``(largest stable, smallest unstable)`` multiplier between ``low`` and ``high``
    (geometric bisection, ``steps`` evaluations after the two ends). ``high`` is returned
    as unstable bound ``inf`` if the loop is still stable there."""
    if not stable(low):
        return 0.0, low
    if stable(high):
        return high, math.inf
    for _ in range(steps):
        mid = math.sqrt(low * high)
        if stable(mid):
            low = mid
        else:
            high = mid
    return low, high


@dataclass
class ScenarioEffort:
    """The study's points of one scenario and its two comparisons."""

    scenario: str
    points: list[Point]
    reference: Point
    matched: Point
    margins: dict[str, tuple[float, float]]
    equal_margin: Point | None


@dataclass
class EffortStudy:
    settings: EffortSettings
    scenarios: list[ScenarioEffort]
    wall_s: float
    episodes: int


class _Runner:
    """Runs batches of points on the statistics' worker pool, counting episodes."""

    def __init__(self, settings: EffortSettings, robot: Mapping[str, Any],
                 progress: Callable[[str], None] | None) -> None:
        self.settings = settings
        self.robot = dict(robot)
        self.progress = progress
        self.episodes = 0

    def tasks(self, point: Point, seeds: int | None = None, noise: bool = True,
              robot: Mapping[str, Any] | None = None) -> list[EpisodeTask]:
        s = self.settings.statistics
        controller: dict[str, Any] = {"k_d": point.k_d}
        if point.lambda_order is not None:
            controller["lambda_order"] = point.lambda_order
        count = self.settings.seeds if seeds is None else seeds
        return [EpisodeTask(point.label, point.scenario, s.first_seed + i,
                            s.noise_std_counts if noise else 0.0,
                            s.initial_offset_std if noise else 0.0, controller,
                            {**self.robot, **(robot or {})}, self.settings.max_steps)
                for i in range(count)]

    def run(self, points: Sequence[Point], what: str, **kw: Any) -> None:
        batches = [self.tasks(p, **kw) for p in points]
        flat = [t for batch in batches for t in batch]
        outcomes = run_tasks(flat, self.settings.statistics.worker_count(), self.progress,
                             what=what)
        self.episodes += len(flat)
        i = 0
        for point, batch in zip(points, batches, strict=True):
            point.runs = outcomes[i:i + len(batch)]
            i += len(batch)


def _stable(outcome: EpisodeOutcome) -> bool:
    return not outcome.fault and outcome.max_true_error < DIVERGED_ERROR


def run_effort_study(scenarios: Sequence[str], settings: EffortSettings | None = None,
                     robot: Mapping[str, Any] | None = None,
                     progress: Callable[[str], None] | None = None) -> EffortStudy:
    """The sweep, the matched-TV and the equal-margin comparison for every scenario."""
    settings = settings or EffortSettings.from_config()
    runner = _Runner(settings, robot or {}, progress)
    started = time.monotonic()
    results = []
    lam0 = 0.1
    for scenario in scenarios:
        points = [Point("tdcfos", scenario, k, None) for k in settings.k_d]
        points += [Point("tdcios", scenario, k, None) for k in settings.k_d]
        points += [Point("tdcfos", scenario, TABLE2_K_D, lam, role="lambda sweep")
                   for lam in settings.lambda_order if not math.isclose(lam, lam0)]
        runner.run(points, f"{scenario} sweep")
        reference = next(p for p in points if p.label == "tdcfos" and p.lambda_order is None
                         and math.isclose(p.k_d, TABLE2_K_D))
        target = reference.mean("torque_variation")
        ios = sorted((p for p in points if p.label == "tdcios"),
                     key=lambda p: abs(math.log(p.mean("torque_variation") / target)))
        tried: dict[float, Point] = {p.k_d: p for p in ios}

        def tv_at(k_d: float, _tried: dict[float, Point] = tried,
                  _scenario: str = scenario) -> float:
            if k_d not in _tried:
                point = Point("tdcios", _scenario, k_d, None, role="matched TV")
                runner.run([point], f"{_scenario} matching TV")
                _tried[k_d] = point
            return _tried[k_d].mean("torque_variation")

        k_match, _, _ = match_by_secant(tv_at, target, ios[0].k_d, ios[1].k_d,
                                        settings.match_tolerance)
        matched = tried[k_match]
        matched.role = "matched TV"
        margins: dict[str, tuple[float, float]] = {}
        for label in ("tdcfos", "tdcios"):
            def stable(multiplier: float, _label: str = label,
                       _scenario: str = scenario) -> bool:
                point = Point(_label, _scenario, TABLE2_K_D * multiplier, None)
                runner.run([point], f"{_scenario} {_label} margin x{multiplier:.2f}",
                           seeds=1, noise=False, robot=IDEAL_DRIVE)
                return _stable(point.runs[0])

            margins[label] = bisect_boundary(stable, *settings.margin_range,
                                             settings.margin_steps)
        equal = None
        fos_low, fos_high = margins["tdcfos"]
        ios_low, ios_high = margins["tdcios"]
        if all(map(math.isfinite, (fos_low, fos_high, ios_low, ios_high))) and fos_low > 0:
            ratio = math.sqrt(ios_low * ios_high) / math.sqrt(fos_low * fos_high)
            equal = Point("tdcios", scenario, TABLE2_K_D * ratio, None,
                          role="equal stability margin")
            runner.run([equal], f"{scenario} equal margin")
        results.append(ScenarioEffort(scenario, points, reference, matched, margins, equal))
    return EffortStudy(settings, results, time.monotonic() - started, runner.episodes)


# -- reports -------------------------------------------------------------------------------


def _row(point: Point, role: str, reference: Point, settings: StatisticsSettings) -> str:
    lam = "" if point.label != "tdcfos" else f"{point.lambda_order or 0.1:g}"
    cells = [point.label, role, f"{point.k_d:.0f}", lam,
             point.interval("torque_variation", settings).format(4),
             point.interval("rmse_norm", settings).format(4),
             point.interval("mae_max", settings).format(4)]
    if point is reference:
        cells.append("")
    else:
        cells.append(bootstrap_reduction(point.values("rmse_norm"), reference.values("rmse_norm"),
                                         settings.bootstrap_resamples,
                                         settings.confidence).format_percent())
    return "| " + " | ".join(cells) + " |"


def format_effort(study: EffortStudy) -> str:
    """Markdown: per scenario the comparison table and the margins."""
    s = study.settings.statistics
    out = [f"Matched effort, headless: {study.settings.seeds} seeds per point, encoder noise "
           f"{s.noise_std_counts:g} counts, initial offset {s.initial_offset_std:g} rad; "
           f"mean and {s.confidence * 100:.0f} % bootstrap interval; {study.episodes} "
           f"episodes in {study.wall_s:.0f} s wall.", ""]
    for r in study.scenarios:
        out.append(f"#### {r.scenario}")
        out.append("")
        out.append("| law | setting | k_d | λ | torque TV (N·m/s) | RMSE norm (rad) | "
                   "MAE max (rad) | RMSE norm reduction by TDCFOS (Table 2) |")
        out.append("|---|---|---|---|---|---|---|---|")
        table2_ios = next(p for p in r.points if p.label == "tdcios"
                          and math.isclose(p.k_d, TABLE2_K_D))
        rows = [(r.reference, "Table 2"), (table2_ios, "Table 2"), (r.matched, "matched TV")]
        if r.equal_margin is not None:
            rows.append((r.equal_margin, "equal stability margin"))
        for point, role in rows:
            out.append(_row(point, role, r.reference, s))
        out.append("")
        tv_ratio = r.matched.mean("torque_variation") / r.reference.mean("torque_variation")
        out.append(f"Matched TV: TDCIOS k_d = {r.matched.k_d:.0f} gives {tv_ratio:.3f} x "
                   "TDCFOS's TV at Table 2 gains.")
        margin_text = []
        for label, (low, high) in r.margins.items():
            margin_text.append(f"{label} diverges between {low:.2f} and {high:.2f} x Table 2 "
                               "k_d" if math.isfinite(high) else
                               f"{label} still stable at {low:.0f} x Table 2 k_d")
        out.append("Stability margin (ideal drive, seed 0, no noise): "
                   + "; ".join(margin_text) + ".")
        out.append("")
    return "\n".join(out)


def write_effort(study: EffortStudy, run_dir: Path, figures: bool = True) -> list[Path]:
    """``effort.json``, ``effort.md`` and one Pareto figure per scenario."""
    payload = {
        "settings": {"k_d": study.settings.k_d, "lambda_order": study.settings.lambda_order,
                     "seeds": study.settings.seeds,
                     "match_tolerance": study.settings.match_tolerance,
                     "statistics": study.settings.statistics.__dict__},
        "wall_s": study.wall_s, "episodes": study.episodes,
        "scenarios": [{"scenario": r.scenario, "margins": r.margins,
                       "points": [p.to_json() for p in r.points],
                       "matched": r.matched.to_json(),
                       "equal_margin": r.equal_margin.to_json() if r.equal_margin else None}
                      for r in study.scenarios],
    }
    written = [run_dir / "effort.json", run_dir / "effort.md"]
    written[0].write_text(json.dumps(payload, indent=2, default=float) + "\n")
    written[1].write_text(format_effort(study) + "\n")
    if figures:
        written += [pareto_figure(r, study.settings.statistics, run_dir)
                    for r in study.scenarios]
    return written


def pareto_figure(result: ScenarioEffort, settings: StatisticsSettings, out: Path) -> Path:
    """RMSE norm against torque TV for every point, the Pareto front, the comparisons."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    groups = (("TDCFOS, k_d sweep (λ = 0.1)", "tdcfos", None, "C0", "o-"),
              ("TDCFOS, λ sweep (Table 2 k_d)", "tdcfos", "lambda sweep", "C2", "s--"),
              ("TDCIOS, k_d sweep", "tdcios", None, "C1", "o-"))
    everything = []
    for title, label, role, color, style in groups:
        sel = [p for p in result.points if p.label == label
               and ((role is None and p.lambda_order is None) or p.role == role)]
        if role == "lambda sweep":
            sel = sorted([*sel, result.reference], key=lambda p: p.lambda_order or 0.1)
        else:
            sel = sorted(sel, key=lambda p: p.k_d)
        x = [p.mean("torque_variation") for p in sel]
        y = [p.mean("rmse_norm") for p in sel]
        lo = [p.interval("rmse_norm", settings) for p in sel]
        yerr = np.array([[yi - iv.low for yi, iv in zip(y, lo, strict=True)],
                         [iv.high - yi for yi, iv in zip(y, lo, strict=True)]])
        ax.errorbar(x, y, yerr=yerr, fmt=style, color=color, label=title, ms=4, capsize=2)
        everything += list(zip(x, y, strict=True))
    front = pareto_front(everything)
    fx, fy = zip(*(everything[i] for i in front), strict=True)
    ax.plot(fx, fy, color="k", lw=6, alpha=0.15, label="Pareto front")
    marks = [(result.reference, "TDCFOS Table 2", "C0", "*"),
             (result.matched, "TDCIOS at matched TV", "C1", "D")]
    if result.equal_margin is not None:
        marks.append((result.equal_margin, "TDCIOS at equal margin", "C3", "P"))
    for point, title, color, marker in marks:
        ax.plot(point.mean("torque_variation"), point.mean("rmse_norm"), marker, color=color,
                ms=12, mec="k", label=title)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("torque total variation, mean of joints (N·m/s)")
    ax.set_ylabel("RMSE norm (rad)")
    ax.set_title(f"Matched effort, {result.scenario} (mean and 95 % interval over seeds)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / f"pareto_{result.scenario}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
