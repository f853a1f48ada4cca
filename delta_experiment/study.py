"""``delta_study``: how each plant effect and each setting moves TDCFOS, TDCIOS and TDC.

The sensitivity study of issue 15 on dask.distributed. Every *cell* is one headless
episode (:func:`delta_experiment.headless.run_episode`): an effect at one level, one law
variant (``tdcfos``, ``tdcios``: ė from the sampled error, ``tdcios_rv``: ė = q̇_d − q̇,
``tdc``), one scenario, one seed. The effects are the actuation keys of ``robot.yaml``
(command delay, current loop, substeps, gear stiffness, backlash, Stribeck friction, torque
ripple, encoder noise, delay and resolution) and the earlier studies (GL memory N, M̄,
payload, external force). Each seed draws the encoder noise and a small initial offset of
``config/experiment.yaml`` (``statistics``), so the seeds differ and the intervals mean
something (a single run of this chaotic loop is one sample: docs/control.md).

Execution: a ``distributed.LocalCluster`` (one single-threaded worker process per core) by
default, or an existing cluster with ``--scheduler tcp://HOST:PORT`` (``dask scheduler``
and ``dask worker`` on more machines, each with this package installed). One task per
episode; the results stream into a tidy CSV table (one row per cell) as they arrive, so an
interrupted study resumes where it stopped: cells already in the table are not run again.
A progress bar with the episode rate and the ETA runs on stderr. At the end: one figure per
effect (RMSE norm and torque TV against the level, per law, 95 % t-intervals over the
seeds), the stability map (share of seeds that left the linear regime, per law and level),
and ``study.md`` (the tables ``docs/studies.md`` is written from).

    delta_study --quick                       # the small grid of the tests (~1 min)
    delta_study --out runs/study              # the full grid; rerun to resume
    delta_study --scheduler tcp://10.0.0.5:8786 --out runs/study
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import datetime as dt
import hashlib
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from delta_common.robot_config import RobotConfig, load_robot_config

LAWS: tuple[str, ...] = ("tdcfos", "tdcios", "tdcios_rv", "tdc")
SCENARIOS: tuple[str, ...] = ("scenario1", "scenario2")
#: Diverged: largest true joint error |q_d - q_true| above this (rad), or a plant fault.
DIVERGENCE_ERROR_BOUND = 0.05
#: Saturated limit cycle: share of steps whose command is at the drive's limit.
SATURATION_SHARE_BOUND = 0.05
#: Damping of the compliant gear, scaled with the stiffness so that every stiffness has the
#: damping ratio of robot_hardware_like.yaml (0.3 N m s/rad at 1000 N m/rad).
GEAR_DAMPING_AT_1000 = 0.3
#: Largest h sqrt(k / M_arm) the study's gear levels are run at (delta_sim.plant allows 0.5).
ARM_OMEGA_H = 0.45
#: Smallest eigenvalue of the arm inertia without the rotor (kg m^2, along both paths).
_ARM_LAMBDA_MIN = 0.0115

COLUMNS: tuple[str, ...] = (
    "effect", "level", "level_value", "baseline", "law", "scenario", "seed",
    "rmse_norm", "mae_max", "torque_tv", "torque_hf_share", "saturated_fraction",
    "error_true_max", "verdict", "fault", "steps", "wall_s", "worker")
#: Torque power above this frequency counts as chattering (Hz).
HIGH_FREQUENCY_CUTOFF_HZ = 50.0
KEY_COLUMNS = ("effect", "level", "law", "scenario", "seed")


class StudyError(ValueError):
    """A study was asked for with bad settings (unknown effect or law, empty grid)."""


# --------------------------------------------------------------------------------------
# The grid
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Level:
    """One level of an effect: what changes against robot.yaml / Table 2."""

    label: str                                     # as the table shows it
    value: float | None                            # for the axis (None: the ideal end)
    robot: Mapping[str, Any] = field(default_factory=dict)         # dotted robot keys
    controller: Mapping[str, Any] = field(default_factory=dict)    # ControllerParams
    disturbances: Mapping[str, Any] | None = None
    noise: float | None = None                    # encoder noise instead of the seeds'
    baseline: bool = False                        # today's plant with Table 2 gains


@dataclass(frozen=True)
class Effect:
    """An effect and its levels; ``quick`` indexes the levels of ``--quick``."""

    name: str
    title: str
    axis: str
    levels: tuple[Level, ...]
    quick: tuple[int, ...] = ()
    laws: tuple[str, ...] = LAWS
    log_axis: bool = False
    ideal_last: bool = False        # the ideal end is the last level (stability limits)


def _gear(stiffness: float, backlash_deg: float = 0.0) -> dict[str, Any]:
    """Robot keys of a compliant gear: damping at the hardware-like ratio, enough substeps."""
    substeps = max(1, math.ceil(1e-3 * math.sqrt(stiffness / _ARM_LAMBDA_MIN) / ARM_OMEGA_H))
    return {"gear.stiffness": stiffness,
            "gear.damping": GEAR_DAMPING_AT_1000 * math.sqrt(stiffness / 1000.0),
            "gear.backlash_deg": backlash_deg, "simulation.substeps": substeps}


def _levels(key: str, values: Iterable[Any], baseline: Any, *, unit: str = "",
            where: str = "robot", labels: Mapping[Any, str] | None = None) -> tuple[Level, ...]:
    out = []
    for value in values:
        label = (labels or {}).get(value, f"{value:g}{unit}" if isinstance(value, float)
                                   else f"{value}{unit}")
        number = None if value is None else float(value)
        out.append(Level(label, number, **{where: {key: value}}, baseline=value == baseline))
    return tuple(out)


def _effects() -> dict[str, Effect]:
    backlash_base = 3.0e4
    effects = [
        Effect("command_delay", "Command delay", "actuation.command_delay_steps (steps)",
               _levels("actuation.command_delay_steps", (0, 1, 2, 3), 0), quick=(0, 1)),
        Effect("current_loop", "Current loop bandwidth",
               "motor.current_loop_bandwidth_hz (Hz; ideal = none)",
               _levels("motor.current_loop_bandwidth_hz",
                       (None, 2000.0, 1000.0, 500.0, 300.0, 250.0, 200.0, 100.0), None,
                       labels={None: "ideal"}), quick=(0, 6), log_axis=True),
        Effect("substeps", "Physics substeps (ZOH)", "simulation.substeps",
               _levels("simulation.substeps", (1, 2, 4, 8), 1), log_axis=True),
        Effect("gear_stiffness", "Gear stiffness (two-mass, damping ratio of the "
               "hardware-like gear)", "gear.stiffness (N·m/rad; rigid = none)",
               (Level("rigid", None, baseline=True),
                *(Level(f"{k:g}", k, robot=_gear(k))
                  for k in (3.0e5, 1.0e5, 3.0e4, 1.0e4, 5.0e3, 3.0e3, 1.0e3))),
               log_axis=True),
        Effect("backlash", f"Gear backlash (on a {backlash_base:g} N·m/rad gear)",
               "gear.backlash_deg (deg)",
               tuple(Level(f"{b:g}", b, robot=_gear(backlash_base, b))
                     for b in (0.0, 0.01, 0.03, 0.1, 0.25, 0.5, 1.0))),
        Effect("stribeck", "Stribeck friction (v_st = 0.02 rad/s)",
               "friction.static (N·m; none = Coulomb only, F_c = 0.05)",
               (Level("none", None, baseline=True),
                *(Level(f"{f:g}", f, robot={"friction.static": f,
                                            "friction.stribeck_velocity": 0.02})
                  for f in (0.06, 0.075, 0.1, 0.15)))),
        Effect("ripple", "Torque ripple (10 periods per motor turn)",
               "motor.torque_ripple (fraction)",
               (Level("0", 0.0, baseline=True),
                *(Level(f"{r:g}", r, robot={"motor.torque_ripple": r,
                                            "motor.ripple_periods_per_rev": 10})
                  for r in (0.01, 0.03, 0.1)))),
        Effect("encoder_noise", "Encoder noise", "encoder.noise_std_counts (counts RMS)",
               tuple(Level(f"{n:g}", n, noise=n, baseline=n == 0.25)
                     for n in (0.0, 0.25, 0.5, 1.0, 2.0))),
        Effect("encoder_delay", "Encoder delay", "encoder.delay_steps (steps)",
               _levels("encoder.delay_steps", (0, 1, 2, 3), 0)),
        Effect("encoder_resolution", "Encoder resolution", "encoder.counts_per_rev",
               _levels("encoder.counts_per_rev", (1024, 4096, 16384, 65536), 4096),
               log_axis=True,
               ideal_last=True),
        Effect("gl_memory", "GL memory N of TDCFOS (eq. 24)", "gl_memory N",
               _levels("gl_memory", (10, 100, 1000, 3000, 10000), 1000,
                       where="controller"), laws=("tdcfos",), log_axis=True,
               ideal_last=True),
        Effect("m_bar", "Inertia estimate M̄ (Table 2: 0.001)", "m_bar (kg·m²)",
               _levels("m_bar", (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02), 0.001,
                       where="controller"), quick=(1, 4), log_axis=True),
        Effect("payload", "Payload on the plate (from t = 0)", "payload (kg)",
               tuple(Level(f"{m:g}", m, disturbances={"payload_mass": m, "payload_time": 0.0}
                           if m else None, baseline=m == 0.0)
                     for m in (0.0, 0.05, 0.1, 0.2))),
        Effect("force", "External step force along x (from t = 1 s)", "force (N)",
               tuple(Level(f"{f:g}", f, disturbances={"force": {
                   "kind": "step", "start_time": 1.0, "end_time": None,
                   "vector": [f, 0.0, 0.0], "frequency": 0.0}} if f else None,
                           baseline=f == 0.0)
                     for f in (0.0, 0.5, 1.0, 2.0))),
    ]
    return {e.name: e for e in effects}


EFFECTS: dict[str, Effect] = _effects()


@dataclass(frozen=True)
class StudySettings:
    """The grid: effects, laws, scenarios, seeds (``full`` and ``quick`` are the presets)."""

    effects: tuple[str, ...] = tuple(EFFECTS)
    laws: tuple[str, ...] = LAWS
    scenarios: tuple[str, ...] = SCENARIOS
    seeds: int = 5
    first_seed: int = 0
    noise_std_counts: float = 0.25       # per-seed encoder noise (config/experiment.yaml)
    initial_offset_std: float = 5.0e-5   # per-seed initial offset, rad per joint
    max_steps: int | None = None
    quick: bool = False

    def __post_init__(self) -> None:
        unknown = [e for e in self.effects if e not in EFFECTS]
        if unknown or not self.effects:
            raise StudyError(f"unknown or no effects {unknown}; valid: {', '.join(EFFECTS)}")
        bad = [law for law in self.laws if law not in LAWS]
        if bad or not self.laws:
            raise StudyError(f"unknown or no laws {bad}; valid: {', '.join(LAWS)}")
        bad = [s for s in self.scenarios if s not in SCENARIOS]
        if bad or not self.scenarios:
            raise StudyError(f"unknown or no scenarios {bad}; valid: {', '.join(SCENARIOS)}")
        if self.seeds < 1:
            raise StudyError(f"seeds must be >= 1, got {self.seeds}")
        if self.max_steps is not None and self.max_steps < 4:
            raise StudyError(f"max_steps must be >= 4, got {self.max_steps}")

    @classmethod
    def full(cls, **changes: Any) -> StudySettings:
        from delta_experiment.statistics import StatisticsSettings

        stats = StatisticsSettings.from_config()
        return cls(noise_std_counts=stats.noise_std_counts,
                   initial_offset_std=stats.initial_offset_std, **changes)

    @classmethod
    def quick_grid(cls, **changes: Any) -> StudySettings:
        """Three effects at two levels, two laws, scenario 1, two seeds, 300 steps."""
        base = {"effects": ("command_delay", "current_loop", "m_bar"),
                "laws": ("tdcfos", "tdcios"), "scenarios": ("scenario1",), "seeds": 2,
                "max_steps": 300, "quick": True}
        return cls.full(**{**base, **changes})

    def levels(self, effect: Effect) -> tuple[Level, ...]:
        if self.quick and effect.quick:
            return tuple(effect.levels[i] for i in effect.quick)
        return effect.levels


@dataclass(frozen=True)
class Cell:
    """One task: one episode of the grid (what a dask worker runs)."""

    effect: str
    level: Level
    law: str
    scenario: str
    seed: int
    noise_std_counts: float
    initial_offset_std: float
    max_steps: int | None
    robot: RobotConfig

    @property
    def key(self) -> tuple[str, str, str, str, str]:
        return (self.effect, self.level.label, self.law, self.scenario, str(self.seed))

    def robot_config(self) -> RobotConfig:
        """The base robot with the level's keys and the seed's encoder noise."""
        noise = self.noise_std_counts if self.level.noise is None else self.level.noise
        return self.robot.with_overrides({"encoder.noise_std_counts": noise,
                                          **self.level.robot})

    def params(self) -> Any:
        """The law variant's ControllerParams with the level's changes."""
        from delta_experiment.variants import variant

        return variant(self.law).params(**dict(self.level.controller))

    @property
    def content(self) -> str:
        """What the episode depends on: cells of two effects with equal content (the
        baseline level of each effect) run once."""
        level = self.level
        text = json.dumps([self.law, self.scenario, self.seed, self.max_steps,
                           repr(self.robot_config()), repr(self.params()),
                           level.disturbances, self.initial_offset_std],
                          sort_keys=True, default=str)
        return hashlib.sha1(text.encode()).hexdigest()


def cells(settings: StudySettings, robot: RobotConfig | None = None) -> list[Cell]:
    """Every cell of the grid, in a stable order."""
    robot = robot or load_robot_config()
    out = []
    for name in settings.effects:
        effect = EFFECTS[name]
        for level in settings.levels(effect):
            for law in (law for law in settings.laws if law in effect.laws):
                for scenario in settings.scenarios:
                    for seed in range(settings.first_seed, settings.first_seed + settings.seeds):
                        out.append(Cell(name, level, law, scenario, seed,
                                        settings.noise_std_counts, settings.initial_offset_std,
                                        settings.max_steps, robot))
    return out


# --------------------------------------------------------------------------------------
# One episode (runs on a worker)
# --------------------------------------------------------------------------------------

def classify(fault: str, error_true_max: float, saturated_fraction: float) -> str:
    """``diverged`` (a plant fault or exception, or a true joint error above 0.05 rad),
    ``saturated`` (the command at the drive's limit ``N K_t i_pk`` on more than 5 % of the
    steps: a relay limit cycle at the actuator limit) or ``stable``."""
    if fault or not math.isfinite(error_true_max) or error_true_max > DIVERGENCE_ERROR_BOUND:
        return "diverged"
    if saturated_fraction > SATURATION_SHARE_BOUND:
        return "saturated"
    return "stable"


def high_frequency_share(tau: np.ndarray, period: float,
                         cutoff_hz: float = HIGH_FREQUENCY_CUTOFF_HZ) -> float:
    """Share of the commanded torque's AC power above ``cutoff_hz``, mean over the joints
    (one-sided ``rfft``, mean removed, no window: each record starts and ends at rest)."""
    x = np.asarray(tau, dtype=float)
    if x.shape[0] < 4 or not np.all(np.isfinite(x)):
        return math.nan
    power = np.abs(np.fft.rfft(x - x.mean(axis=0), axis=0)) ** 2
    freq = np.fft.rfftfreq(x.shape[0], period)
    total = power[1:].sum(axis=0)
    high = power[freq > cutoff_hz].sum(axis=0)
    return float(np.mean(np.divide(high, total, out=np.zeros_like(high), where=total > 0)))


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return f"local:{os.getpid()}"


def run_cell(cell: Cell) -> dict[str, Any]:
    """Run one cell headless; the table row (an exception of the law or plant is a fault)."""
    from delta_control.metrics import chattering_total_variation, tracking_metrics
    from delta_experiment.headless import run_episode
    from delta_experiment.statistics import initial_offset
    from delta_experiment.variants import variant

    level = cell.level
    row: dict[str, Any] = {
        "effect": cell.effect, "level": level.label,
        "level_value": "" if level.value is None else level.value,
        "baseline": level.baseline, "law": cell.law, "scenario": cell.scenario,
        "seed": cell.seed, "worker": _worker_name()}
    started = time.perf_counter()
    try:
        robot = cell.robot_config()
        law = variant(cell.law)
        params = cell.params()
        with contextlib.redirect_stdout(sys.stderr):
            record = run_episode(law.law, cell.scenario, robot_cfg=robot, params=params,
                                 seed=cell.seed, max_steps=cell.max_steps,
                                 disturbances=level.disturbances,
                                 initial_offset=initial_offset(cell.seed,
                                                               cell.initial_offset_std))
        m = record.metrics
        true = tracking_metrics(record.q_d, record.q_true)
        limit = robot.drive_torque_limit
        row.update({
            "rmse_norm": float(m.rmse_norm), "mae_max": float(m.mae_max),
            "torque_hf_share": high_frequency_share(record.tau, robot.sampling_period),
            "torque_tv": float(np.mean(chattering_total_variation(record.tau,
                                                                  robot.sampling_period)))
            if len(record.t) >= 2 else math.nan,
            # The law clips its command to the drive's limit (torque_limit): at the limit
            # on a joint = saturated.
            "saturated_fraction": float(np.mean(np.any(
                np.abs(record.tau) >= limit * (1.0 - 1e-9), axis=1))),
            "error_true_max": float(true.mae_max), "fault": record.fault,
            "steps": len(record.t)})
    except Exception as exc:  # the plant or the law refused: a diverged cell, not a crash
        row.update({"rmse_norm": math.nan, "mae_max": math.nan, "torque_tv": math.nan,
                    "torque_hf_share": math.nan, "saturated_fraction": math.nan,
                    "error_true_max": math.nan,
                    "fault": f"{type(exc).__name__}: {exc}", "steps": 0})
    row["wall_s"] = time.perf_counter() - started
    row["verdict"] = classify(row["fault"], row["error_true_max"], row["saturated_fraction"])
    return row


def _failed_row(cell: Cell, fault: str) -> dict[str, Any]:
    return {"law": cell.law, "scenario": cell.scenario, "seed": cell.seed,
            "rmse_norm": math.nan, "mae_max": math.nan, "torque_tv": math.nan,
            "torque_hf_share": math.nan,
            "saturated_fraction": math.nan, "error_true_max": math.nan, "fault": fault,
            "steps": 0, "wall_s": math.nan, "worker": "", "verdict": "diverged"}


# --------------------------------------------------------------------------------------
# The table (resume)
# --------------------------------------------------------------------------------------

def read_table(path: Path) -> list[dict[str, Any]]:
    """The rows of a study table (numbers parsed); [] if it does not exist yet."""
    if not path.exists():
        return []
    rows = []
    with path.open(newline="") as stream:
        for raw in csv.DictReader(stream):
            row: dict[str, Any] = dict(raw)
            for key in ("rmse_norm", "mae_max", "torque_tv", "torque_hf_share",
                        "saturated_fraction", "error_true_max", "wall_s"):
                row[key] = float(row[key]) if row.get(key) not in ("", None) else math.nan
            row["level_value"] = (float(row["level_value"]) if row.get("level_value")
                                  not in ("", None) else None)
            row["seed"] = int(row["seed"])
            row["steps"] = int(row["steps"] or 0)
            row["baseline"] = row.get("baseline") == "True"
            rows.append(row)
    return rows


class TableWriter:
    """Appends rows to the CSV table as they arrive (a header on a new file), flushed."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        new = not path.exists() or path.stat().st_size == 0
        self.stream: TextIO = path.open("a", newline="")
        self.writer = csv.DictWriter(self.stream, fieldnames=COLUMNS, extrasaction="ignore")
        if new:
            self.writer.writeheader()
            self.stream.flush()

    def write(self, row: Mapping[str, Any]) -> None:
        self.writer.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v)
                              for k, v in row.items()})
        self.stream.flush()

    def close(self) -> None:
        self.stream.close()


# --------------------------------------------------------------------------------------
# Progress
# --------------------------------------------------------------------------------------

def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    whole = round(seconds)
    h, rest = divmod(whole, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60}:{rest % 60:02d}"


class Progress:
    """A progress bar with rate and ETA: redrawn in place on a terminal, else a line every
    5 % (or 30 s)."""

    def __init__(self, total: int, stream: TextIO = sys.stderr, width: int = 30) -> None:
        self.total, self.stream, self.width = total, stream, width
        self.done = self.failed = 0
        self.started = time.monotonic()
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._last_line = -math.inf
        self._last_share = -1.0

    def line(self) -> str:
        elapsed = time.monotonic() - self.started
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else math.inf
        share = self.done / self.total if self.total else 1.0
        bar = "#" * round(share * self.width)
        failed = f", {self.failed} diverged" if self.failed else ""
        return (f"[{bar:<{self.width}}] {self.done}/{self.total} episodes{failed} | "
                f"{rate:.2f} ep/s | elapsed {_clock(elapsed)} | ETA {_clock(eta)}")

    def update(self, diverged: bool = False) -> None:
        self.done += 1
        self.failed += int(diverged)
        now, share = time.monotonic(), self.done / max(1, self.total)
        if self.tty:
            self.stream.write("\r" + self.line())
            if self.done == self.total:
                self.stream.write("\n")
        elif (share - self._last_share >= 0.05 or now - self._last_line >= 30.0
              or self.done == self.total):
            self.stream.write(self.line() + "\n")
            self._last_share, self._last_line = share, now
        self.stream.flush()


# --------------------------------------------------------------------------------------
# Running on dask.distributed
# --------------------------------------------------------------------------------------

@dataclass
class RunSummary:
    """What one invocation did (for the report header and docs/benchmarks.md)."""

    episodes_run: int
    episodes_skipped: int
    wall_s: float
    workers: int
    scheduler: str

    @property
    def episodes_per_s(self) -> float:
        return self.episodes_run / self.wall_s if self.wall_s > 0 else math.nan


def _client(scheduler: str | None, workers: int | None,
            connect_timeout_s: float = 30.0) -> tuple[Any, Any]:
    """``(client, cluster or None)``: the existing scheduler, or a fresh LocalCluster."""
    import dask
    from distributed import Client, LocalCluster

    dask.config.set({"distributed.comm.timeouts.connect": f"{connect_timeout_s}s"})
    if scheduler:
        return Client(scheduler, timeout=f"{connect_timeout_s}s"), None
    n = workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=40)
    return Client(cluster), cluster


def run_study(settings: StudySettings, table: Path, *, scheduler: str | None = None,
              workers: int | None = None, robot: RobotConfig | None = None,
              connect_timeout_s: float = 30.0, progress_stream: TextIO = sys.stderr,
              log: Callable[[str], None] = print) -> RunSummary:
    """Run every cell of ``settings`` that ``table`` does not hold yet; rows appended."""
    from distributed import as_completed

    grid = cells(settings, robot)
    done = {tuple(str(r[k]) for k in KEY_COLUMNS) for r in read_table(table)}
    todo = [c for c in grid if c.key not in done]
    skipped = len(grid) - len(todo)
    log(f"delta_study: {len(grid)} cells, {skipped} already in {table}, {len(todo)} to run")
    started = time.monotonic()
    if not todo:
        return RunSummary(0, skipped, 0.0, 0, scheduler or "none")
    # Cells of equal content (the baseline level of several effects) run once.
    by_content: dict[str, list[Cell]] = {}
    for cell in todo:
        by_content.setdefault(cell.content, []).append(cell)
    client, cluster = _client(scheduler, workers, connect_timeout_s)
    writer = TableWriter(table)
    try:
        n_workers = len(client.scheduler_info().get("workers", {}))
        where = scheduler or f"LocalCluster ({n_workers} workers)"
        log(f"delta_study: {len(by_content)} episodes on {where}")
        progress = Progress(len(by_content), progress_stream)
        futures = {client.submit(run_cell, group[0], pure=False, retries=1): key
                   for key, group in by_content.items()}
        for future in as_completed(futures):
            group = by_content[futures[future]]
            try:
                row = future.result()
            except Exception as exc:  # the worker died twice on it (retries=1)
                row = _failed_row(group[0], f"worker: {type(exc).__name__}: {exc}")
            for cell in group:
                writer.write({**row, "effect": cell.effect, "level": cell.level.label,
                              "level_value": "" if cell.level.value is None
                              else cell.level.value, "baseline": cell.level.baseline})
            progress.update(row["verdict"] == "diverged")
    finally:
        writer.close()
        client.close()
        if cluster is not None:
            cluster.close()
    wall = time.monotonic() - started
    return RunSummary(len(by_content), skipped, wall, n_workers, scheduler or "LocalCluster")


# --------------------------------------------------------------------------------------
# Statistics, figures, Markdown
# --------------------------------------------------------------------------------------

def t_interval(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float, float]:
    """``(mean, low, high)``: Student-t interval of the mean over the seeds (NaN dropped)."""
    from scipy import stats

    x = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if len(x) == 0:
        return math.nan, math.nan, math.nan
    mean = float(x.mean())
    if len(x) == 1:
        return mean, mean, mean
    half = float(stats.t.ppf(0.5 + confidence / 2.0, len(x) - 1) * x.std(ddof=1)
                 / math.sqrt(len(x)))
    return mean, mean - half, mean + half


@dataclass(frozen=True)
class CellSummary:
    """One (effect, level, law, scenario) over its seeds."""

    rmse: tuple[float, float, float]
    tv: tuple[float, float, float]
    verdicts: dict[str, int]
    seeds: int

    @property
    def verdict(self) -> str:
        """The majority verdict (ties: the worse one)."""
        order = ("diverged", "saturated", "stable")
        return max(order, key=lambda v: (self.verdicts.get(v, 0), -order.index(v)))

    @property
    def unstable_share(self) -> float:
        return 1.0 - self.verdicts.get("stable", 0) / self.seeds if self.seeds else math.nan


def summarise(rows: Sequence[Mapping[str, Any]]) -> dict[tuple[str, str, str, str], CellSummary]:
    groups: dict[tuple[str, str, str, str], list[Mapping[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["effect"], row["level"], row["law"], row["scenario"]),
                          []).append(row)
    out = {}
    for key, group in groups.items():
        verdicts: dict[str, int] = {}
        for row in group:
            verdicts[row["verdict"]] = verdicts.get(row["verdict"], 0) + 1
        out[key] = CellSummary(t_interval([r["rmse_norm"] for r in group]),
                               t_interval([r["torque_tv"] for r in group]), verdicts,
                               len(group))
    return out


LAW_TITLES = {"tdcfos": "TDCFOS", "tdcios": "TDCIOS", "tdcios_rv": "TDCIOS (ė = q̇_d − q̇)",
              "tdc": "TDC"}


def _present(effect: Effect, rows: Sequence[Mapping[str, Any]]) -> tuple[list[Level], list[str]]:
    labels = {r["level"] for r in rows if r["effect"] == effect.name}
    levels = [lv for lv in effect.levels if lv.label in labels]
    laws = [law for law in LAWS if any(r["law"] == law and r["effect"] == effect.name
                                       for r in rows)]
    return levels, laws


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_effect(effect: Effect, rows: Sequence[Mapping[str, Any]], out: Path) -> str | None:
    """``<effect>.png``: RMSE norm and torque TV against the level, per law and scenario,
    with 95 % t-intervals over the seeds (markers: o stable, s limit cycle, x diverged)."""
    levels, laws = _present(effect, rows)
    if not levels:
        return None
    plt = _plt()
    summary = summarise(rows)
    scenarios = [s for s in SCENARIOS if any(r["scenario"] == s for r in rows)]
    fig, axes = plt.subplots(len(scenarios), 2, figsize=(11, 3.4 * len(scenarios)),
                             squeeze=False)
    x = np.arange(len(levels))
    markers = {"stable": "o", "saturated": "s", "diverged": "x"}
    for row_i, scenario in enumerate(scenarios):
        for col, (metric, label) in enumerate((("rmse", "RMSE norm (rad)"),
                                               ("tv", "torque TV (N·m/s)"))):
            ax = axes[row_i][col]
            for j, law in enumerate(laws):
                cs = [summary.get((effect.name, lv.label, law, scenario)) for lv in levels]
                mean = np.array([getattr(c, metric)[0] if c else np.nan for c in cs])
                low = np.array([getattr(c, metric)[1] if c else np.nan for c in cs])
                high = np.array([getattr(c, metric)[2] if c else np.nan for c in cs])
                offset = (j - (len(laws) - 1) / 2) * 0.06
                line = ax.errorbar(x + offset, mean, yerr=[mean - low, high - mean],
                                   capsize=3, label=LAW_TITLES[law], lw=1.2)
                for xi, c, m in zip(x, cs, mean, strict=True):
                    if c is not None and math.isfinite(m):
                        ax.plot(xi + offset, m, markers[c.verdict], color=line[0].get_color(),
                                ms=6, mfc="none" if c.verdict != "stable" else None)
            ax.set_xticks(x, [lv.label + (" *" if lv.baseline else "") for lv in levels],
                          fontsize=8)
            ax.set_yscale("log")
            ax.set_ylabel(label)
            ax.set_title(f"{scenario}", fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
            if row_i == 0 and col == 0:
                ax.legend(fontsize=7)
        axes[-1][0].set_xlabel(effect.axis + "  (* = robot.yaml / Table 2)")
        axes[-1][1].set_xlabel(effect.axis)
    fig.suptitle(f"{effect.title}: mean over seeds, 95 % t-interval "
                 "(o stable, s limit cycle, x diverged)", fontsize=10)
    fig.tight_layout()
    name = f"{effect.name}.png"
    fig.savefig(out / name, dpi=100)
    plt.close(fig)
    return name


def plot_stability_map(rows: Sequence[Mapping[str, Any]], out: Path) -> str | None:
    """``stability_map.png``: per effect level (rows) and law x scenario (columns), the
    share of seeds that left the linear regime (limit cycle or diverged)."""
    summary = summarise(rows)
    labels, data = [], []
    columns = [(law, s) for law in LAWS for s in SCENARIOS
               if any(r["law"] == law and r["scenario"] == s for r in rows)]
    for effect in EFFECTS.values():
        levels, _ = _present(effect, rows)
        for lv in levels:
            labels.append(f"{effect.name}: {lv.label}" + (" *" if lv.baseline else ""))
            data.append([summary[(effect.name, lv.label, law, s)].unstable_share
                         if (effect.name, lv.label, law, s) in summary else np.nan
                         for law, s in columns])
    if not data:
        return None
    plt = _plt()
    grid = np.array(data, dtype=float)
    fig, ax = plt.subplots(figsize=(2.0 + 1.0 * len(columns), 1.2 + 0.22 * len(labels)))
    image = ax.imshow(grid, aspect="auto", cmap="RdYlGn_r", vmin=0.0, vmax=1.0)
    ax.set_yticks(range(len(labels)), labels, fontsize=7)
    ax.set_xticks(range(len(columns)), [f"{LAW_TITLES[law]}\n{s}" for law, s in columns],
                  fontsize=7, rotation=30, ha="right")
    for i in range(grid.shape[0]):
        for j in range(grid.shape[1]):
            c = summary.get((labels[i].split(": ")[0], labels[i].split(": ")[1].rstrip(" *"),
                             columns[j][0], columns[j][1]))
            if c is not None and c.verdict != "stable":
                ax.text(j, i, "L" if c.verdict == "saturated" else "D", ha="center",
                        va="center", fontsize=6)
    fig.colorbar(image, ax=ax, label="share of seeds not stable", shrink=0.5)
    ax.set_title("Where each law leaves its linear regime (L limit cycle, D diverged; "
                 "* = robot.yaml / Table 2)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "stability_map.png", dpi=100)
    plt.close(fig)
    return "stability_map.png"


def _fmt(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{x:.3g}"


def stability_limits(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, str]]:
    """Per effect and law, walking the levels from the ideal end (the first level, or the
    last where ``Effect.ideal_last``; M̄ from its low end): the last level where the majority
    of every scenario's seeds is stable, and the first where it is not."""
    summary = summarise(rows)
    out = []
    for effect in EFFECTS.values():
        levels, laws = _present(effect, rows)
        if len(levels) < 2:
            continue
        walk = levels[::-1] if effect.ideal_last else levels
        for law in laws:
            last_ok, first_bad, kind = "", "", ""
            for lv in walk:
                verdicts = [summary[(effect.name, lv.label, law, s)].verdict
                            for s in SCENARIOS if (effect.name, lv.label, law, s) in summary]
                if all(v == "stable" for v in verdicts):
                    if not first_bad:
                        last_ok = lv.label
                elif not first_bad:
                    first_bad = lv.label
                    kind = "diverged" if "diverged" in verdicts else "limit cycle"
            out.append({"effect": effect.name, "law": law, "last_stable": last_ok or "none",
                        "first_unstable": first_bad or "none", "kind": kind})
    return out


def markdown(rows: Sequence[Mapping[str, Any]], figures: Mapping[str, str],
             header: Sequence[str]) -> str:
    """``study.md``: the header, the stability limits, one table per effect."""
    summary = summarise(rows)
    out = [*header, "", "## Where the laws leave their linear regime", "",
           "Levels walked from the ideal end (the top of each table below; from the "
           "bottom for encoder resolution and GL memory N; M̄ from its low end). "
           "*Last stable*: the last "
           "level before the first one at which the majority of the seeds of some scenario "
           "was not stable; *first unstable*: that level and what happened there (limit "
           "cycle = the command at the drive's limit on more than "
           f"{SATURATION_SHARE_BOUND:.0%} of the steps; diverged = a plant fault or a true "
           f"error beyond {DIVERGENCE_ERROR_BOUND} rad).", "",
           "| effect | law | last stable | first unstable | there |", "|---|---|---|---|---|"]
    for lim in stability_limits(rows):
        out.append(f"| {lim['effect']} | {LAW_TITLES[lim['law']]} | {lim['last_stable']} | "
                   f"{lim['first_unstable']} | {lim['kind']} |")
    for effect in EFFECTS.values():
        levels, laws = _present(effect, rows)
        if not levels:
            continue
        scenarios = [s for s in SCENARIOS if any(r["scenario"] == s and r["effect"] ==
                                                 effect.name for r in rows)]
        out += ["", f"### {effect.title}", "",
                f"`{effect.axis}`. RMSE norm (rad): mean over the seeds [95 % t-interval]; "
                "torque TV (N·m/s): mean; verdicts: seeds stable / limit cycle / diverged; "
                "* = robot.yaml / Table 2.", ""]
        head = ["level", "law"]
        for s in scenarios:
            head += [f"RMSE norm sc. {s[-1]}", f"TV sc. {s[-1]}", f"S/L/D sc. {s[-1]}"]
        out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for lv in levels:
            for law in laws:
                line = [lv.label + (" *" if lv.baseline else ""), LAW_TITLES[law]]
                for s in scenarios:
                    c = summary.get((effect.name, lv.label, law, s))
                    if c is None:
                        line += ["–", "–", "–"]
                        continue
                    v = c.verdicts
                    line += [f"{_fmt(c.rmse[0])} [{_fmt(c.rmse[1])}, {_fmt(c.rmse[2])}]",
                             f"{c.tv[0]:.0f}" if math.isfinite(c.tv[0]) else "–",
                             f"{v.get('stable', 0)}/{v.get('saturated', 0)}/"
                             f"{v.get('diverged', 0)}"]
                out.append("| " + " | ".join(line) + " |")
        if effect.name in figures:
            out += ["", f"![{effect.title}]({figures[effect.name]})"]
    if "stability_map" in figures:
        out += ["", "### Stability map", "", f"![stability map]({figures['stability_map']})"]
    return "\n".join(out) + "\n"


def report(table: Path, out: Path, header: Sequence[str], figures: bool = True) -> Path:
    """Figures and ``study.md`` from the table into ``out``; the Markdown's path."""
    rows = read_table(table)
    names: dict[str, str] = {}
    if figures:
        for effect in EFFECTS.values():
            name = plot_effect(effect, rows, out)
            if name:
                names[effect.name] = name
        name = plot_stability_map(rows, out)
        if name:
            names["stability_map"] = name
    path = out / "study.md"
    path.write_text(markdown(rows, names, header))
    return path


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="delta_study", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true",
                        help="a small grid (3 effects x 2 levels, 2 laws, scenario 1, 2 seeds, "
                        "300 steps) for tests and CI")
    parser.add_argument("--scheduler", default="", metavar="tcp://HOST:PORT",
                        help="an existing dask scheduler (default: a LocalCluster here)")
    parser.add_argument("--connect-timeout", type=float, default=30.0, metavar="S",
                        help="seconds to wait for the scheduler (default 30)")
    parser.add_argument("--workers", type=int, default=0,
                        help="LocalCluster worker processes (default: one per core)")
    parser.add_argument("--out", default="", help="study folder: table, figures, study.md "
                        "(default: runs/study, runs/study-quick with --quick); rerun with "
                        "the same folder to resume")
    parser.add_argument("--effects", nargs="+", default=None, choices=list(EFFECTS))
    parser.add_argument("--laws", nargs="+", default=None, choices=list(LAWS))
    parser.add_argument("--scenarios", nargs="+", default=None, choices=list(SCENARIOS))
    parser.add_argument("--seeds", type=int, default=None, help="seeds per cell (default 5; "
                        "quick 2)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="stop each episode after this many steps")
    parser.add_argument("--robot-config", default="", metavar="FILE",
                        help="base robot (default config/robot.yaml)")
    parser.add_argument("--no-figures", action="store_true")
    parser.add_argument("--docs", default="", metavar="FILE",
                        help="also write the Markdown report there (docs/studies.md)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from delta_common.config import ConfigError

    changes = {k: tuple(v) if isinstance(v, list) else v
               for k, v in (("effects", args.effects), ("laws", args.laws),
                            ("scenarios", args.scenarios), ("seeds", args.seeds),
                            ("max_steps", args.max_steps)) if v is not None}
    try:
        settings = (StudySettings.quick_grid(**changes) if args.quick
                    else StudySettings.full(**changes))
        robot = load_robot_config(args.robot_config or None)
    except (StudyError, ConfigError) as exc:
        print(f"delta_study: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out or ("runs/study-quick" if args.quick else "runs/study"))
    out.mkdir(parents=True, exist_ok=True)
    table = out / "study.csv"
    command = "delta_study " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        summary = run_study(settings, table, scheduler=args.scheduler or None,
                            workers=args.workers or None, robot=robot,
                            connect_timeout_s=args.connect_timeout)
    except OSError as exc:  # the scheduler cannot be reached
        print(f"delta_study: cannot reach the scheduler {args.scheduler}: {exc}",
              file=sys.stderr)
        return 1
    rows = read_table(table)
    state = {"command": command.strip(), "date": dt.datetime.now().isoformat(timespec="seconds"),
             "wall_s": summary.wall_s, "episodes_run": summary.episodes_run,
             "episodes_skipped": summary.episodes_skipped, "workers": summary.workers,
             "scheduler": summary.scheduler, "episodes_per_s": summary.episodes_per_s,
             "settings": dataclasses.asdict(settings), "rows": len(rows),
             "machine": {"cores": os.cpu_count(), "arch": platform.machine(),
                         "python": platform.python_version()}}
    runs_path = out / "runs.json"
    runs = json.loads(runs_path.read_text()) if runs_path.exists() else []
    runs.append(state)
    runs_path.write_text(json.dumps(runs, indent=2, default=str))
    episode_wall = sum(r["wall_s"] for r in rows if math.isfinite(r["wall_s"]))
    header = [f"Command: `{state['command']}`",
              f"Date: {state['date']}; {len(rows)} rows in `{table.name}`; this invocation "
              f"ran {summary.episodes_run} episodes in {summary.wall_s:.0f} s wall on "
              f"{summary.workers} workers ({summary.scheduler}), "
              f"{summary.episodes_per_s:.2f} episodes/s; all invocations: "
              f"{sum(r['wall_s'] for r in runs):.0f} s wall, {episode_wall:.0f} s of "
              f"episodes (runs.json); machine {os.cpu_count()} cores, {platform.machine()}."]
    path = report(table, out, header, figures=not args.no_figures)
    if args.docs:
        Path(args.docs).write_text(path.read_text())
    print(f"delta_study: table {table}, report {path}"
          + (f", figures in {out}" if not args.no_figures else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
