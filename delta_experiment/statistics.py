"""Seeded repeats of the headless experiment and bootstrap intervals (no ROS).

One run of the deterministic experiment is one sample of a chaotic system: the quantised
encoder and the ``sign(s)`` switch make a perturbation of 1e-12 in a gain flip one
decision of ``sign(s)`` near the surface and send the run along another path, and the RMSE
norm of single runs then spreads by about 5 % (docs/control.md, "Statistics"). A
reduction between two laws is only worth reporting with its interval. Each seed draws

* Gaussian encoder noise (``noise_std_counts``, counts before rounding), and
* a random initial offset of the robot from the path's first point
  (``initial_offset_std`` rad per joint, the robot at rest there),

both from ``config/experiment.yaml``. Every law sees the same seeds, and the intervals of
a reduction resample the seeds *paired* (one resample of seed indices for both laws).

The decomposition of the total reduction (TDCFOS against ``tdcios_rv``, the first wave's
baseline) into the share of the ``ė`` estimator (``tdcios_rv`` → ``tdcios``) and the share
of the fractional order (``tdcios`` → ``tdcfos``) is additive in points of the baseline:
``(I_rv - F)/I_rv = (I_rv - I_s)/I_rv + (I_s - F)/I_rv``.
"""

from __future__ import annotations

import functools
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from delta_common import config as shared_config
from delta_common.robot_config import RobotConfig, as_robot_config

__all__ = [
    "DECOMPOSITION",
    "EpisodeOutcome",
    "EpisodeTask",
    "Interval",
    "StatisticsConfigError",
    "StatisticsSettings",
    "bootstrap_mean",
    "bootstrap_reduction",
    "decomposition_intervals",
    "format_statistics",
    "run_episode_task",
    "run_tasks",
    "seed_study",
]

#: (total baseline, intermediate, candidate) of the decomposition line.
DECOMPOSITION = ("tdcios_rv", "tdcios", "tdcfos")


class StatisticsConfigError(ValueError):
    """A setting of ``config/experiment.yaml`` (section ``statistics``) is bad."""


def _number(section: Mapping[str, Any], key: str, kind: type, low: float,
            high: float = math.inf) -> Any:
    if key not in section:
        raise StatisticsConfigError(f"statistics.{key}: missing")
    value = section[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise StatisticsConfigError(f"statistics.{key}: must be a number, got {value!r}")
    if kind is int and float(value) != int(value):
        raise StatisticsConfigError(f"statistics.{key}: must be an integer, got {value!r}")
    value = kind(value)
    if not (math.isfinite(value) and low <= value <= high):
        raise StatisticsConfigError(f"statistics.{key}: must be in [{low}, {high}], got {value}")
    return value


@dataclass(frozen=True)
class StatisticsSettings:
    """The seeds and intervals of the statistics (``config/experiment.yaml``).

    Attributes:
        seeds: repeats per (law, scenario).
        first_seed: seeds are ``first_seed .. first_seed + seeds - 1``.
        noise_std_counts: encoder noise, counts (before rounding).
        initial_offset_std: initial offset from the path's start, rad per joint.
        bootstrap_resamples: resamples of the seeds per interval.
        confidence: level of the percentile intervals, e.g. 0.95.
        workers: processes running the episodes (0 = one per core).
    """

    seeds: int = 10
    first_seed: int = 0
    noise_std_counts: float = 0.25
    initial_offset_std: float = 5.0e-5
    bootstrap_resamples: int = 10000
    confidence: float = 0.95
    workers: int = 2

    @classmethod
    def from_config(cls, path: str | os.PathLike[str] | None = None,
                    **changes: Any) -> StatisticsSettings:
        """Read section ``statistics`` of ``config/experiment.yaml`` (or ``path``)."""
        data = shared_config.load_yaml(path or shared_config.config_path("experiment"))
        section = data.get("statistics")
        if not isinstance(section, dict):
            raise StatisticsConfigError("section 'statistics' missing from the experiment "
                                        "config")
        section = {**section, **changes}
        return cls(
            seeds=_number(section, "seeds", int, 2, 10_000),
            first_seed=_number(section, "first_seed", int, 0, 2**31),
            noise_std_counts=_number(section, "noise_std_counts", float, 0.0, 100.0),
            initial_offset_std=_number(section, "initial_offset_std", float, 0.0, 0.1),
            bootstrap_resamples=_number(section, "bootstrap_resamples", int, 100, 10**7),
            confidence=_number(section, "confidence", float, 0.5, 0.999),
            workers=_number(section, "workers", int, 0, 256),
        )

    @property
    def seed_values(self) -> range:
        return range(self.first_seed, self.first_seed + self.seeds)

    def worker_count(self) -> int:
        return self.workers or (os.cpu_count() or 1)


@dataclass(frozen=True)
class EpisodeTask:
    """One headless episode: a law variant on a scenario with one seed.

    ``controller`` overrides controller parameters (a gain sweep); ``robot`` replaces keys
    of the robot config as ``{"section.key": value}``.
    """

    label: str
    scenario: str
    seed: int
    noise_std_counts: float = 0.0
    initial_offset_std: float = 0.0
    controller: Mapping[str, Any] = field(default_factory=dict)
    robot: Mapping[str, Any] = field(default_factory=dict)
    max_steps: int | None = None


@dataclass(frozen=True)
class EpisodeOutcome:
    """The figures of one episode (measured joint angles against the reference)."""

    task: EpisodeTask
    rmse: tuple[float, float, float]
    mae: tuple[float, float, float]
    rmse_norm: float
    mae_max: float
    torque_variation: float
    torque_peak: float
    fault: str
    wall_s: float
    max_true_error: float = 0.0


def initial_offset(seed: int, std: float) -> NDArray[np.float64]:
    """The seed's initial offset (rad, ``(3,)``), independent of the encoder noise stream."""
    if std <= 0.0:
        return np.zeros(3)
    return np.random.default_rng([seed, 0x0FF5E7]).normal(0.0, std, 3)


def _robot_config(task: EpisodeTask, base: RobotConfig | Mapping[str, Any] | None
                  ) -> RobotConfig:
    """The robot of ``task``: ``base`` (default: robot.yaml) with its encoder noise and its
    dotted overrides (checked: an unknown key is a :class:`RobotConfigError`)."""
    return as_robot_config(base).with_overrides(
        {"encoder.noise_std_counts": task.noise_std_counts, **task.robot})


def run_episode_task(task: EpisodeTask,
                     robot_base: RobotConfig | Mapping[str, Any] | None = None
                     ) -> EpisodeOutcome:
    """Run ``task`` headless (:func:`delta_experiment.headless.run_episode`)."""
    from delta_experiment.headless import run_episode
    from delta_experiment.variants import variant

    params = variant(task.label).params(**dict(task.controller))
    record = run_episode(params.law, task.scenario, robot_cfg=_robot_config(task, robot_base),
                         params=params, seed=task.seed, max_steps=task.max_steps,
                         initial_offset=initial_offset(task.seed, task.initial_offset_std))
    m = record.metrics
    return EpisodeOutcome(
        task=task, rmse=tuple(float(x) for x in m.rmse),  # type: ignore[arg-type]
        mae=tuple(float(x) for x in m.mae),  # type: ignore[arg-type]
        rmse_norm=float(m.rmse_norm), mae_max=float(m.mae_max),
        torque_variation=record.torque_variation,
        torque_peak=float(np.abs(record.tau).max()), fault=record.fault,
        wall_s=record.wall_time_s,
        max_true_error=float(np.abs(record.q_d - record.q_true).max()))


def _quiet_worker() -> None:
    """Import PyBullet with stderr silenced: it prints its build time from C on import,
    once per worker, into the progress output. Later errors still reach stderr."""
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet  # noqa: F401
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def run_tasks(tasks: Sequence[EpisodeTask], workers: int = 2,
              progress: Callable[[str], None] | None = None,
              what: str = "episodes",
              robot: RobotConfig | None = None) -> list[EpisodeOutcome]:
    """Run ``tasks`` on ``workers`` processes (1: in this process); results in task order.

    ``progress`` gets a line every few episodes: done/total, episodes per second, ETA.
    ``robot`` is the robot the tasks' overrides apply to (default: robot.yaml).
    """
    run_task = functools.partial(run_episode_task, robot_base=robot)
    total = len(tasks)
    started = time.monotonic()
    outcomes: list[EpisodeOutcome] = []
    step = max(1, total // 10)

    def report(done: int) -> None:
        if progress is None or not (done % step == 0 or done == total):
            return
        elapsed = time.monotonic() - started
        rate = done / elapsed if elapsed > 0 else float("nan")
        eta = (total - done) / rate if rate > 0 else float("nan")
        progress(f"{what}: {done}/{total} done, {rate:.1f}/s, ETA {eta:.0f} s")

    if workers <= 1 or total <= 2:  # a pool costs more than it saves on one or two runs
        for i, task in enumerate(tasks, 1):
            outcomes.append(run_task(task))
            report(i)
        return outcomes
    # fork: workers start in milliseconds and need no ``if __name__ == "__main__"`` guard in
    # the caller's script; the runner's process holds no DDS participant when it forks.
    context = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=min(workers, total), mp_context=context,
                             initializer=_quiet_worker) as pool:
        for i, outcome in enumerate(pool.map(run_task, tasks), 1):
            outcomes.append(outcome)
            report(i)
    return outcomes


# -- intervals ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Interval:
    """A point estimate and its bootstrap percentile interval."""

    estimate: float
    low: float
    high: float
    confidence: float = 0.95

    @property
    def significant(self) -> bool:
        """False when the interval contains 0 (for a reduction: not significant)."""
        return not (self.low <= 0.0 <= self.high)

    def format(self, digits: int = 4, unit: str = "") -> str:
        return (f"{self.estimate:.{digits}g}{unit} [{self.low:.{digits}g}, "
                f"{self.high:.{digits}g}]")

    def format_points(self) -> str:
        """``12.3 [10.1, 14.0] points`` (a share of a reduction, in percentage points)."""
        text = f"{self.estimate:.1f} [{self.low:.1f}, {self.high:.1f}] points"
        return text if self.significant else text + " (not significant)"

    def format_percent(self) -> str:
        text = f"{self.estimate:.1f} % [{self.low:.1f}, {self.high:.1f}]"
        return text if self.significant else text + " (not significant)"


def _resample_indices(n: int, resamples: int, seed: int) -> NDArray[np.int64]:
    return np.random.default_rng(seed).integers(0, n, size=(resamples, n))


def _percentiles(values: NDArray[np.float64], confidence: float) -> tuple[float, float]:
    tail = (1.0 - confidence) / 2.0 * 100.0
    low, high = np.percentile(values, [tail, 100.0 - tail])
    return float(low), float(high)


def bootstrap_mean(values: Iterable[float], resamples: int = 10000,
                   confidence: float = 0.95, seed: int = 0) -> Interval:
    """Mean of ``values`` and its percentile bootstrap interval."""
    data = np.asarray(list(values), dtype=np.float64)
    if data.ndim != 1 or data.size < 2 or not np.all(np.isfinite(data)):
        raise ValueError(f"need at least 2 finite values, got {data}")
    means = data[_resample_indices(data.size, resamples, seed)].mean(axis=1)
    return Interval(float(data.mean()), *_percentiles(means, confidence), confidence)


def bootstrap_reduction(baseline: Iterable[float], candidate: Iterable[float],
                        resamples: int = 10000, confidence: float = 0.95,
                        seed: int = 0) -> Interval:
    """``(1 - mean(candidate)/mean(baseline)) * 100`` with a paired bootstrap interval
    (``baseline[i]`` and ``candidate[i]`` are the same seed)."""
    b = np.asarray(list(baseline), dtype=np.float64)
    c = np.asarray(list(candidate), dtype=np.float64)
    if b.shape != c.shape or b.size < 2:
        raise ValueError(f"paired samples of equal length >= 2 needed, got {b.shape}, "
                         f"{c.shape}")
    index = _resample_indices(b.size, resamples, seed)
    ratios = (1.0 - c[index].mean(axis=1) / b[index].mean(axis=1)) * 100.0
    return Interval(float((1.0 - c.mean() / b.mean()) * 100.0),
                    *_percentiles(ratios, confidence), confidence)


def decomposition_intervals(total_baseline: Sequence[float], intermediate: Sequence[float],
                            candidate: Sequence[float], resamples: int = 10000,
                            confidence: float = 0.95, seed: int = 0
                            ) -> dict[str, Interval]:
    """Shares of the total reduction, in points of the total baseline (paired seeds).

    ``estimator = (B - I)/B``, ``fractional = (I - C)/B``, ``total = (B - C)/B`` (percent);
    the first two add up to the third in every resample.
    """
    b, i, c = (np.asarray(x, dtype=np.float64) for x in (total_baseline, intermediate,
                                                          candidate))
    if not (b.shape == i.shape == c.shape) or b.size < 2:
        raise ValueError("three paired samples of equal length >= 2 needed")
    index = _resample_indices(b.size, resamples, seed)
    mb, mi, mc = (x[index].mean(axis=1) for x in (b, i, c))
    point = {"estimator": (b.mean() - i.mean()) / b.mean(),
             "fractional": (i.mean() - c.mean()) / b.mean(),
             "total": (b.mean() - c.mean()) / b.mean()}
    draws = {"estimator": (mb - mi) / mb, "fractional": (mi - mc) / mb,
             "total": (mb - mc) / mb}
    return {k: Interval(float(point[k] * 100.0), *_percentiles(draws[k] * 100.0, confidence),
                        confidence) for k in point}


# -- the study of the main job ---------------------------------------------------------


@dataclass
class SeedStudy:
    """Outcomes by ``(scenario, label)`` in seed order, and the settings they used."""

    settings: StatisticsSettings
    outcomes: dict[tuple[str, str], list[EpisodeOutcome]]
    wall_s: float

    def values(self, scenario: str, label: str, metric: str) -> list[float]:
        return [float(getattr(o, metric)) for o in self.outcomes[(scenario, label)]]

    def scenarios(self) -> list[str]:
        return list(dict.fromkeys(s for s, _ in self.outcomes))

    def labels(self, scenario: str) -> list[str]:
        return [label for s, label in self.outcomes if s == scenario]

    def faults(self) -> list[str]:
        return [f"{o.task.scenario}/{o.task.label} seed {o.task.seed}: {o.fault}"
                for runs in self.outcomes.values() for o in runs if o.fault]

    def to_json(self) -> dict[str, Any]:
        s = self.settings
        return {
            "settings": s.__dict__,
            "wall_s": self.wall_s,
            "episodes": [
                {"scenario": o.task.scenario, "law": o.task.label, "seed": o.task.seed,
                 "rmse": o.rmse, "mae": o.mae, "rmse_norm": o.rmse_norm,
                 "mae_max": o.mae_max, "torque_variation": o.torque_variation,
                 "torque_peak": o.torque_peak, "fault": o.fault}
                for runs in self.outcomes.values() for o in runs],
        }


def seed_study(labels: Sequence[str], scenarios: Sequence[str],
               settings: StatisticsSettings | None = None,
               progress: Callable[[str], None] | None = None,
               robot: RobotConfig | None = None) -> SeedStudy:
    """Every (scenario, label) for every seed of ``settings``, headless, on ``robot``
    (default: robot.yaml)."""
    settings = settings or StatisticsSettings.from_config()
    tasks = [EpisodeTask(label, scenario, seed, settings.noise_std_counts,
                         settings.initial_offset_std)
             for scenario in scenarios for label in labels for seed in settings.seed_values]
    started = time.monotonic()
    done = run_tasks(tasks, settings.worker_count(), progress, what="seeded episodes",
                     robot=robot)
    outcomes: dict[tuple[str, str], list[EpisodeOutcome]] = {}
    for outcome in done:
        outcomes.setdefault((outcome.task.scenario, outcome.task.label), []).append(outcome)
    return SeedStudy(settings, outcomes, time.monotonic() - started)


def format_statistics(study: SeedStudy, reference: str = "tdcfos") -> str:
    """Markdown: mean [CI] per (scenario, law) and the reductions of ``reference``."""
    from delta_experiment.tables import SCENARIO_TITLES
    from delta_experiment.variants import variant

    s = study.settings
    level = f"{s.confidence * 100:.0f} %"
    out = [f"Seeded headless repeats: {s.seeds} seeds per (law, scenario), encoder noise "
           f"{s.noise_std_counts:g} counts, initial offset {s.initial_offset_std:g} rad per "
           f"joint; mean and {level} bootstrap interval over the seeds "
           f"({s.bootstrap_resamples} paired resamples); {study.wall_s:.1f} s wall.", ""]
    kw = {"resamples": s.bootstrap_resamples, "confidence": s.confidence}
    for scenario in study.scenarios():
        labels = study.labels(scenario)
        out.append(f"#### {SCENARIO_TITLES.get(scenario, scenario)}, {s.seeds} seeds")
        out.append("")
        out.append("| law | RMSE norm (rad) | MAE max (rad) | torque TV (N·m/s) | "
                   f"RMSE norm reduction by {variant(reference).title} | "
                   "MAE max reduction |")
        out.append("|---|---|---|---|---|---|")
        for label in labels:
            cells = [variant(label).title]
            for metric in ("rmse_norm", "mae_max", "torque_variation"):
                cells.append(bootstrap_mean(study.values(scenario, label, metric),
                                            **kw).format())
            if label != reference and reference in labels:
                for metric in ("rmse_norm", "mae_max"):
                    cells.append(bootstrap_reduction(
                        study.values(scenario, label, metric),
                        study.values(scenario, reference, metric), **kw).format_percent())
            else:
                cells += ["", ""]
            out.append("| " + " | ".join(cells) + " |")
        if all(label in labels for label in DECOMPOSITION):
            out.append("")
            for metric, title in (("rmse_norm", "RMSE norm"), ("mae_max", "MAE max")):
                parts = decomposition_intervals(
                    *(study.values(scenario, label, metric) for label in DECOMPOSITION), **kw)
                out.append(
                    f"Split of the {title} reduction of TDCFOS against "
                    f"{variant(DECOMPOSITION[0]).title} "
                    f"({parts['total'].format_percent()}): ė estimator "
                    f"({variant(DECOMPOSITION[0]).title} → {variant(DECOMPOSITION[1]).title}) "
                    f"{parts['estimator'].format_points()}, fractional order "
                    f"({variant(DECOMPOSITION[1]).title} → TDCFOS) "
                    f"{parts['fractional'].format_points()}.")
                out.append("")
        out.append("")
    faults = study.faults()
    if faults:
        out.append("Faults: " + "; ".join(faults))
        out.append("")
    return "\n".join(out)


def write_study(study: SeedStudy, path: Path) -> None:
    """The study's episodes as JSON."""
    import json

    path.write_text(json.dumps(study.to_json(), indent=2) + "\n")
