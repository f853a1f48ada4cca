"""Studies beyond the paper, headless and ROS-free: ``python -m delta_experiment.studies``.

Every run goes through :func:`delta_experiment.headless.run_episode` (same loop, plant,
reference and laws as the Tables 3/4 experiment); a study only changes its inputs:
controller parameters, a modified copy of the robot config, or disturbances.

1. ``gl_memory``: GL short memory N (eq. 24) of TDCFOS on scenarios 1 and 2: RMSE norm,
   MAE max, chattering, controller cost per step (``delta_control.laws.benchmark_step``).
2. ``m_bar``: sweep of the inertia estimate M̄ (Table 2: 0.001) for TDCFOS and TDCIOS on
   scenario 2, with the verdict defined in :func:`classify`, beside the TDE condition
   ``‖I − M⁻¹M̄‖ < 1`` (eq. 5 and its stability condition) evaluated with the plant's
   joint-side inertia ``M(q)`` along the path; the same sweep with the drive's current and
   voltage limits lifted shows the small-signal stability of the loop itself.
3. ``robustness``: payload on the plate and an external force on the plate for TDCFOS,
   TDCIOS and TDC on scenario 1: per-joint RMSE/MAE and reductions.
4. ``chattering``: per law and joint, total variation of the commanded torque per second
   and the share of its power above a cut-off frequency (50 Hz), both scenarios, Table 2.
5. ``encoder``: encoder resolution (counts per motor revolution) against the RMSE norm per
   law on scenario 1, measured (quantised, what Tables 3/4 use) and true.

Outputs: Markdown tables on stdout (with progress lines), and a run folder
(``delta_experiment.results.new_run_dir``) with ``studies.json``, ``studies.md`` and one
PNG figure per study (two for chattering, one per scenario).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from delta_common.config import load_scenarios
from delta_common.robot_config import RobotConfig, RobotConfigError, as_robot_config
from delta_control.fractional import gl_coefficients
from delta_control.laws import ControllerInputError, ControllerParams, benchmark_step
from delta_control.metrics import (
    MetricsError,
    chattering_total_variation,
    reduction_percent,
    tracking_metrics,
)
from delta_experiment.headless import run_episode
from delta_experiment.results import new_run_dir
from delta_sim.model import MassModel, inertia_report
from delta_sim.plant import PlantError, scenario_reference
from delta_traj.kinematics import DeltaGeometry
from delta_traj.trajectory import PickAndPlaceTrajectory

FloatArray = NDArray[np.float64]

STUDY_NAMES: tuple[str, ...] = ("gl_memory", "m_bar", "robustness", "chattering", "encoder")
LAW_TITLES = {"tdcfos": "TDCFOS", "tdcios": "TDCIOS", "tdc": "TDC"}

#: Divergence: largest true joint error |q_d - q_true| above this (rad) on any joint.
DIVERGENCE_ERROR_BOUND = 0.05
#: Saturated limit cycle: share of steps whose commanded torque exceeds the drive's clamp.
SATURATION_SHARE_BOUND = 0.05
#: Chattering: torque power above this frequency counts as high-frequency (Hz).
HIGH_FREQUENCY_CUTOFF_HZ = 50.0
#: Current and voltage of the "ideal actuator" (drive limits lifted) in the M̄ study.
_IDEAL_DRIVE = {"motor.peak_current": 1.0e6, "motor.supply_voltage": 1.0e7}

# Documented columns (JSON keys) of each study's main table.
GL_MEMORY_COLUMNS = ("scenario", "gl_memory", "window_s", "rmse_norm", "mae_max",
                     "tv_per_s", "us_per_step", "dc_gain", "hold_bound", "verdict_long_rest",
                     "error_long_rest")
M_BAR_COLUMNS = ("law", "m_bar", "m_bar_over_lambda_min", "tde_norm_max", "tde_condition",
                 "verdict", "rmse_norm", "mae_max", "tv_per_s", "saturated_share",
                 "verdict_ideal_drive", "fault_ideal_drive")
ROBUSTNESS_COLUMNS = ("case", "law", "rmse_1", "rmse_2", "rmse_3", "mae_1", "mae_2", "mae_3",
                      "rmse_norm", "mae_max", "rmse_norm_change_pct", "verdict")
ROBUSTNESS_REDUCTION_COLUMNS = ("case", "rmse_norm_vs_tdcios", "mae_max_vs_tdcios",
                                "rmse_joint_vs_tdcios", "rmse_norm_vs_tdc", "mae_max_vs_tdc")
CHATTERING_COLUMNS = ("scenario", "law", "joint", "tv_per_s", "hf_share_pct", "hf_rms",
                      "tau_rms")
ENCODER_COLUMNS = ("counts_per_rev", "resolution", "law", "rmse_norm", "rmse_norm_true",
                   "mae_max", "rmse_over_resolution", "tv_per_s", "verdict")


class StudyError(ValueError):
    """A study was asked for with bad settings (unknown name, empty grid, bad value)."""


# --------------------------------------------------------------------------------------
# Measures
# --------------------------------------------------------------------------------------

def torque_high_frequency(tau: ArrayLike, period: float,
                          cutoff_hz: float = HIGH_FREQUENCY_CUTOFF_HZ
                          ) -> tuple[FloatArray, FloatArray]:
    """Share of the torque's AC power above ``cutoff_hz`` and the RMS of that part, per joint.

    The mean is removed and the record is not windowed: it starts and ends at rest at the
    same pose, so it is nearly periodic, and Parseval holds exactly for the one-sided
    ``numpy.fft.rfft`` spectrum. Returns ``(share in [0, 1], rms in N·m)``, each ``(joints,)``.

    Raises:
        MetricsError: fewer than 4 samples, non-finite values, or a bad period / cut-off.
    """
    x = np.asarray(tau, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] < 4:
        raise MetricsError(f"tau must have shape (n >= 4, joints), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise MetricsError("tau holds NaN or infinite values")
    if not (math.isfinite(period) and period > 0.0):
        raise MetricsError(f"period must be finite and > 0, got {period!r}")
    if not (math.isfinite(cutoff_hz) and 0.0 < cutoff_hz < 0.5 / period):
        raise MetricsError(f"cutoff_hz must lie in (0, Nyquist = {0.5 / period:g}), "
                           f"got {cutoff_hz!r}")
    n = x.shape[0]
    spectrum = np.fft.rfft(x - x.mean(axis=0), axis=0)
    power = np.abs(spectrum) ** 2
    power[1:] *= 2.0                 # one-sided: every bin but DC ...
    if n % 2 == 0:
        power[-1] /= 2.0             # ... and Nyquist (n even) stands for two
    freq = np.fft.rfftfreq(n, period)
    total = power[1:].sum(axis=0)
    high = power[freq > cutoff_hz].sum(axis=0)
    share = np.divide(high, total, out=np.zeros_like(high), where=total > 0.0)
    return share, np.sqrt(high) / n


def drive_torque_limit(robot_cfg: RobotConfig | Mapping[str, Any]) -> float:
    """Largest joint torque command the drive passes on: ``N K_t i_peak`` (N·m).

    The drive converts ``τ_cmd`` to a current nominally, ``i = τ_cmd / (N K_t)``, and clamps
    it at the peak current (docs/plant.md); beyond this command the plant gets no more.
    """
    return as_robot_config(robot_cfg).drive_torque_limit


@dataclasses.dataclass(frozen=True)
class EpisodeSummary:
    """The figures a study needs from one :func:`run_episode` (arrays dropped)."""

    law: str
    scenario: str
    label: str
    steps: int
    wall_s: float
    fault: str                 # plant fault or exception text, "" if none
    rmse: FloatArray           # per joint, measured (quantised) angles, as Tables 3/4
    mae: FloatArray
    rmse_norm: float
    mae_max: float
    rmse_true_norm: float      # same with the true joint angles
    error_true_max: float      # largest |q_d - q_true| over joints and steps (rad)
    tv_per_s: FloatArray       # total variation of the commanded torque per second
    hf_share: FloatArray       # share of torque power above the cut-off
    hf_rms: FloatArray         # RMS of the torque above the cut-off (N·m)
    tau_rms: FloatArray        # RMS of the commanded torque (N·m)
    saturated_share: float     # share of steps with |τ_cmd| > drive clamp on any joint
    tau_peak: float            # largest |τ_cmd| (N·m)

    @property
    def verdict(self) -> str:
        return classify(self)


def classify(summary: EpisodeSummary, error_bound: float = DIVERGENCE_ERROR_BOUND,
             saturation_bound: float = SATURATION_SHARE_BOUND) -> str:
    """``"diverged"``, ``"saturated"`` or ``"stable"``.

    * diverged: the plant reported a fault (joint limit, joint speed above
      ``joint_limits.max_velocity``, loop-closure gap, non-finite state; the run stops
      there), the law or the plant raised (e.g. a non-finite torque), or the true joint
      error ``|q_d − q_true|`` exceeded ``error_bound`` (0.05 rad) on some joint.
    * saturated: not diverged, but the commanded torque exceeded the drive's clamp
      ``N K_t i_peak`` on more than ``saturation_bound`` (5 %) of the steps: the torque is a
      relay limit cycle at the actuator limit, i.e. the small-signal loop is not stable and
      only the drive's limit keeps the plant on the path.
    * stable: neither.
    """
    if summary.fault or not math.isfinite(summary.error_true_max):
        return "diverged"
    if summary.error_true_max > error_bound:
        return "diverged"
    if summary.saturated_share > saturation_bound:
        return "saturated"
    return "stable"


def _summarise(record: Any, label: str, period: float, torque_limit: float) -> EpisodeSummary:
    m = record.metrics
    m_true = tracking_metrics(record.q_d, record.q_true)
    n = len(record.t)
    if n >= 4:
        tv = chattering_total_variation(record.tau, period)
        share, hf_rms = torque_high_frequency(record.tau, period)
    else:
        tv = share = hf_rms = np.full(3, np.nan)
    return EpisodeSummary(
        law=record.law, scenario=record.scenario, label=label, steps=n,
        wall_s=float(record.wall_time_s), fault=record.fault,
        rmse=np.asarray(m.rmse, dtype=float), mae=np.asarray(m.mae, dtype=float),
        rmse_norm=float(m.rmse_norm), mae_max=float(m.mae_max),
        rmse_true_norm=float(m_true.rmse_norm), error_true_max=float(m_true.mae_max),
        tv_per_s=tv, hf_share=share, hf_rms=hf_rms,
        tau_rms=np.sqrt(np.mean(record.tau**2, axis=0)),
        # At (the law clips its command to the drive's limit, docs/control.md) or beyond.
        saturated_share=float(np.mean(np.any(np.abs(record.tau) >= torque_limit * (1 - 1e-9),
                                             axis=1))),
        tau_peak=float(np.max(np.abs(record.tau))),
    )


def _failed_summary(law: str, scenario: str, label: str, wall_s: float,
                    message: str) -> EpisodeSummary:
    nan3 = np.full(3, np.nan)
    return EpisodeSummary(law, scenario, label, 0, wall_s, message, nan3, nan3, math.nan,
                          math.nan, math.nan, math.nan, nan3, nan3, nan3, nan3, math.nan,
                          math.nan)


# --------------------------------------------------------------------------------------
# Running episodes (through run_episode, cached)
# --------------------------------------------------------------------------------------

class EpisodeRunner:
    """Runs :func:`run_episode` with overrides, prints a progress line, caches summaries.

    The same (law, scenario, parameter overrides, robot overrides, disturbances) is run
    once per runner: the default Table 2 run of scenario 1 serves several studies. The
    plant is deterministic (same seed, same inputs, bit-identical), so this changes nothing.
    """

    def __init__(self, *, robot_cfg: RobotConfig | Mapping[str, Any] | None = None,
                 scenarios_cfg: dict[str, Any] | None = None,
                 params: ControllerParams | None = None, seed: int = 0,
                 max_steps: int | None = None, settle_s: float | None = None,
                 log: Callable[[str], None] | None = print) -> None:
        self.robot_cfg = as_robot_config(robot_cfg)
        self.scenarios_cfg = scenarios_cfg if scenarios_cfg is not None else load_scenarios()
        self.params = params if params is not None else ControllerParams.from_ros_params_file()
        self.seed = seed
        if max_steps is not None and max_steps < 4:
            raise StudyError(f"max_steps must be >= 4, got {max_steps}")
        self.max_steps = max_steps
        self.settle_s = settle_s
        self.log = log
        self.period = self.robot_cfg.sampling_period
        self.episodes_run = 0
        self.sim_steps = 0
        self._cache: dict[str, EpisodeSummary] = {}

    def robot(self, overrides: Mapping[str, Any] | None = None) -> RobotConfig:
        """The robot config with dotted-key overrides applied (checked: StudyError)."""
        if not overrides:
            return self.robot_cfg
        try:
            return self.robot_cfg.with_overrides(overrides)
        except RobotConfigError as exc:
            raise StudyError(f"robot override: {exc}") from None

    def run(self, law: str, scenario: str, *, params: Mapping[str, Any] | None = None,
            robot: Mapping[str, Any] | None = None,
            disturbances: Mapping[str, Any] | None = None, settle_s: float | None = None,
            tag: str = "", label: str | None = None) -> EpisodeSummary:
        """One episode (or its cached summary).

        ``params``: ControllerParams fields to change; ``robot``: dotted robot-config keys
        to change (e.g. ``{"encoder.counts_per_rev": 1024}``); ``disturbances``: as
        ``DeltaPlant``; ``settle_s``: rest recorded after the path (default: the runner's,
        else run_episode's); ``tag`` and ``label`` only name the run in the progress line.
        """
        params = dict(params or {})
        robot = dict(robot or {})
        settle = settle_s if settle_s is not None else self.settle_s
        key = json.dumps([law, scenario, sorted(params.items()), sorted(robot.items()),
                          disturbances, settle, self.max_steps, self.seed], default=str,
                          sort_keys=True)
        if label is None:
            label = ", ".join(f"{k}={v}" for k, v in {**params, **robot}.items())
            if disturbances:
                label = (label + ", " if label else "") + json.dumps(disturbances,
                                                                     sort_keys=True)
        if settle_s is not None:
            label = (label + ", " if label else "") + f"rest {settle_s:g} s"
        if key in self._cache:
            if self.log is not None:
                self.log(f"  {tag}{scenario} {law} {label or 'Table 2'}: cached")
            return self._cache[key]
        robot_cfg = self.robot(robot)
        law_params = self.params.replace(**params) if params else self.params
        extra: dict[str, Any] = {}
        if settle is not None:
            extra["settle_s"] = settle
        started = time.perf_counter()
        try:
            record = run_episode(law, scenario, robot_cfg=robot_cfg,
                                 scenarios_cfg=self.scenarios_cfg, params=law_params,
                                 seed=self.seed, max_steps=self.max_steps,
                                 disturbances=dict(disturbances) if disturbances else None,
                                 **extra)
        except (PlantError, ControllerInputError, MetricsError, FloatingPointError) as exc:
            wall = time.perf_counter() - started
            summary = _failed_summary(law, scenario, label, wall,
                                      f"{type(exc).__name__}: {exc}")
        else:
            summary = _summarise(record, label, self.period, drive_torque_limit(robot_cfg))
        self.episodes_run += 1
        self.sim_steps += summary.steps
        self._cache[key] = summary
        if self.log is not None:
            note = f", {summary.verdict.upper()} ({summary.fault})" if summary.fault else ""
            if not note and summary.verdict != "stable":
                note = f", {summary.verdict.upper()}"
            self.log(f"  {tag}{scenario} {law} {label or 'Table 2'}: {summary.steps} steps "
                     f"in {summary.wall_s:.2f} s, RMSE norm {summary.rmse_norm:.3e} rad, "
                     f"MAE max {summary.mae_max:.3e} rad{note}")
        return summary


# --------------------------------------------------------------------------------------
# Settings and results
# --------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class StudySettings:
    """Grids of the five studies. :meth:`full` and :meth:`quick` are the CLI's presets."""

    gl_memories: tuple[int, ...] = (10, 100, 1000, 3000, 10000)
    gl_scenarios: tuple[str, ...] = ("scenario1", "scenario2")
    gl_long_rest_s: float = 2.0   # second run per N with this rest after the path (0: off)
    gl_hold_memory: int = 10      # memory of the k_p hold check (long rest, all scenarios)
    gl_hold_k_p: tuple[float, ...] = (1.0, 20.0)  # switching gains tried there (may be empty)
    benchmark_steps: int = 2000   # short windows, best of many: robust to other jobs' load
    benchmark_repeats: int = 7    # interleaved rounds over all N (step_costs)
    m_bars: tuple[float, ...] = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.01, 0.02, 0.03)
    m_bar_laws: tuple[str, ...] = ("tdcfos", "tdcios")
    m_bar_scenario: str = "scenario2"
    m_bar_bisections: int = 6     # refinements of the ideal-drive stability boundary (0: off)
    robustness_laws: tuple[str, ...] = ("tdcfos", "tdcios", "tdc")
    robustness_scenario: str = "scenario1"
    robustness_cases: tuple[str, ...] = ("none", "payload_0.1kg", "payload_0.2kg",
                                         "payload_0.2kg_at_b", "force_step", "force_sine")
    chattering_laws: tuple[str, ...] = ("tdcfos", "tdcios", "tdc")
    chattering_scenarios: tuple[str, ...] = ("scenario1", "scenario2")
    encoder_counts: tuple[int, ...] = (1024, 4096, 16384, 65536)
    encoder_laws: tuple[str, ...] = ("tdcfos", "tdcios", "tdc")
    encoder_scenario: str = "scenario1"

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, tuple) and not value and field.name != "gl_hold_k_p":
                raise StudyError(f"{field.name} must not be empty")
        if any(int(n) < 1 for n in self.gl_memories):
            raise StudyError(f"gl_memories must be >= 1, got {self.gl_memories}")
        if any(not (math.isfinite(m) and m > 0.0) for m in self.m_bars):
            raise StudyError(f"m_bars must be finite and > 0, got {self.m_bars}")
        if any(int(c) < 1 for c in self.encoder_counts):
            raise StudyError(f"encoder_counts must be >= 1, got {self.encoder_counts}")
        unknown = set(self.robustness_cases) - set(ROBUSTNESS_CASES)
        if unknown:
            raise StudyError(f"unknown robustness cases {sorted(unknown)}; valid: "
                             f"{', '.join(ROBUSTNESS_CASES)}")
        if not (math.isfinite(self.gl_long_rest_s) and self.gl_long_rest_s >= 0.0):
            raise StudyError(f"gl_long_rest_s must be >= 0, got {self.gl_long_rest_s}")
        if self.benchmark_steps < 1 or self.benchmark_repeats < 1 or self.m_bar_bisections < 0:
            raise StudyError("benchmark_steps, benchmark_repeats must be >= 1, "
                             "m_bar_bisections >= 0")

    @classmethod
    def full(cls) -> StudySettings:
        return cls()

    @classmethod
    def quick(cls) -> StudySettings:
        return cls(gl_memories=(10, 1000), gl_hold_k_p=(), benchmark_steps=1000,
                   benchmark_repeats=3, m_bars=(0.001, 0.005, 0.03), m_bar_bisections=0,
                   robustness_cases=("none", "payload_0.2kg"), encoder_counts=(1024, 4096))


@dataclasses.dataclass
class StudyResult:
    """One study: its table(s) as rows of plain values, notes, and figure files."""

    name: str
    title: str
    columns: tuple[str, ...]
    rows: list[dict[str, Any]]
    notes: list[str] = dataclasses.field(default_factory=list)
    tables: dict[str, tuple[tuple[str, ...], list[dict[str, Any]]]] = dataclasses.field(
        default_factory=dict)   # extra tables: name -> (columns, rows)
    figures: list[str] = dataclasses.field(default_factory=list)
    wall_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        """Plain JSON values; non-finite numbers become ``null``."""
        return _finite({"title": self.title, "columns": list(self.columns), "rows": self.rows,
                        "notes": self.notes,
                        "tables": {k: {"columns": list(c), "rows": r}
                                   for k, (c, r) in self.tables.items()},
                        "figures": self.figures, "wall_s": self.wall_s})


def _finite(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, np.ndarray):
        return _finite(value.tolist())
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def _mean(values: ArrayLike) -> float:
    return float(np.mean(np.asarray(values, dtype=float)))


def _ok(summary: EpisodeSummary, value: float) -> float | None:
    """A tracking figure of a run, or None when the run diverged (the figure means nothing)."""
    return None if summary.verdict == "diverged" else value


# --------------------------------------------------------------------------------------
# Study 1: GL memory
# --------------------------------------------------------------------------------------

def truncated_static_gain(order: float, memory: int, period: float) -> float:
    """Static (DC) gain of the GL operator of ``order`` truncated at memory N (eq. 24).

    ``h^{-a} Σ_{j=0..N} c_j``: zero for the exact operator of order > 0 on a constant
    signal; with a short memory it is not. For ``1 < a < 2`` the sum is negative, so
    ``k_d D^{1+λ} e`` in TDCFOS's ``u`` (eq. 28) holds a positive feedback
    ``k_d |Σ c_j| h^{-1-λ} e`` on the error.
    """
    return float(np.sum(gl_coefficients(order, int(memory) + 1)) * period ** (-order))


def step_costs(memories: Sequence[int], steps: int, rounds: int,
               params: ControllerParams) -> dict[Any, float]:
    """µs per TDCFOS step for each memory, plus ``"tdcios"`` (N = 1000) for reference.

    ``benchmark_step`` once per memory and round, the memories interleaved, and the best
    round kept: load from other processes then spreads over all memories instead of
    spoiling one of them.
    """
    best: dict[Any, float] = {}
    for _ in range(rounds):
        for key in (*(int(m) for m in memories), "tdcios"):
            law, memory = ("tdcios", 1000) if key == "tdcios" else ("tdcfos", key)
            us = benchmark_step(law, memory, steps=steps, repeats=1, params=params)
            best[key] = min(best.get(key, math.inf), us)
    return best


def gl_memory_study(runner: EpisodeRunner, settings: StudySettings) -> StudyResult:
    """TDCFOS with GL memory N (eq. 24): tracking, chattering and cost per controller step.

    Each N runs twice: with the experiment's rest after the path (figures comparable with
    Tables 3/4) and, if ``gl_long_rest_s`` > 0, with a long rest, to see whether the error
    stays bounded once the robot stands still.
    """
    rows: list[dict[str, Any]] = []
    lam = float(runner.params.lambda_order)
    k_d = float(np.min(runner.params.k_d))
    k_p = float(np.min(runner.params.k_p))
    per_n = 2 if settings.gl_long_rest_s > 0 else 1
    total = per_n * len(settings.gl_memories) * len(settings.gl_scenarios)
    index = 0
    costs = step_costs(settings.gl_memories, settings.benchmark_steps,
                       settings.benchmark_repeats, runner.params)
    reference_us = costs.pop("tdcios")
    for memory in settings.gl_memories:
        cost = costs[int(memory)]
        dc_gain = k_d * truncated_static_gain(1.0 + lam, memory, runner.period)
        for scenario in settings.gl_scenarios:
            index += 1
            s = runner.run("tdcfos", scenario, params={"gl_memory": int(memory)},
                           tag=f"[gl_memory {index}/{total}] ")
            row = {"scenario": scenario, "gl_memory": int(memory),
                   "window_s": (int(memory) + 1) * runner.period,
                   "rmse_norm": _ok(s, s.rmse_norm), "mae_max": _ok(s, s.mae_max),
                   "tv_per_s": _ok(s, _mean(s.tv_per_s)), "us_per_step": cost,
                   "dc_gain": dc_gain,
                   "hold_bound": k_p / abs(dc_gain) if dc_gain < 0 else None,
                   "verdict": s.verdict, "fault": s.fault,
                   "rmse": s.rmse.tolist(), "tv_joint": s.tv_per_s.tolist(),
                   "verdict_long_rest": None, "error_long_rest": None}
            if settings.gl_long_rest_s > 0:
                index += 1
                sl = runner.run("tdcfos", scenario, params={"gl_memory": int(memory)},
                                settle_s=settings.gl_long_rest_s,
                                tag=f"[gl_memory {index}/{total}] ")
                row["verdict_long_rest"] = sl.verdict
                row["error_long_rest"] = sl.error_true_max
                row["fault_long_rest"] = sl.fault
            rows.append(row)
    hold_rows = []
    if settings.gl_long_rest_s > 0 and settings.gl_hold_k_p:
        memory = int(settings.gl_hold_memory)
        dc_gain = k_d * truncated_static_gain(1.0 + lam, memory, runner.period)
        for k_p_try in sorted({*settings.gl_hold_k_p, k_p}):
            row = {"gl_memory": memory, "k_p": k_p_try, "hold_bound": k_p_try / abs(dc_gain)}
            for scenario in settings.gl_scenarios:
                sl = runner.run("tdcfos", scenario,
                                params={"gl_memory": memory, "k_p": k_p_try},
                                settle_s=settings.gl_long_rest_s, tag="[gl_memory k_p hold] ")
                row[f"{scenario}_verdict"] = sl.verdict
                row[f"{scenario}_error"] = sl.error_true_max
            hold_rows.append(row)
    notes = [f"TDCFOS, Table 2 gains, λ = {lam}; `tv_per_s` is the mean over the joints of "
             "the commanded torque's total variation per second; `us_per_step` from "
             f"`benchmark_step('tdcfos', N)` (best of {settings.benchmark_repeats} interleaved "
             f"rounds of {settings.benchmark_steps} steps; TDCIOS for reference: "
             f"{reference_us:.1f} µs).",
             "`dc_gain` = k_d·h^(−1−λ)·Σ_{j≤N} c_j(1+λ) (1/s²): static gain of the truncated "
             "k_d·D^(1+λ) in u (eq. 28); negative = positive feedback on e. The switching "
             "term k_p·sign(s) can hold it only while |e| < `hold_bound` = k_p/|dc_gain| "
             "(rad).",
             f"`verdict_long_rest`, `error_long_rest`: the same run with "
             f"{settings.gl_long_rest_s:g} s of rest after the path (verdict as in the M̄ "
             "study; error = largest true |q_d − q|, rad).",
             "Windows longer than the run (N + 1 > steps) reach back into the pre-history, "
             "which is the first error e_0 (docs/control.md)."]
    tables = extra_json(reference_us_tdcios=reference_us)
    if hold_rows:
        columns = ("gl_memory", "k_p", "hold_bound",
                   *(f"{sc}_{key}" for sc in settings.gl_scenarios
                     for key in ("verdict", "error")))
        tables[f"N = {settings.gl_hold_memory}, long rest, switching gain k_p"] = (columns,
                                                                                 hold_rows)
        notes.append(f"k_p table: N = {settings.gl_hold_memory} with "
                     f"{settings.gl_long_rest_s:g} s rest and other switching gains k_p "
                     "(a check of the hold bound; Table 2: k_p = 5.461).")
    return StudyResult("gl_memory", "GL memory N of TDCFOS", GL_MEMORY_COLUMNS, rows, notes,
                       tables)


def extra_json(**values: Any) -> dict[str, tuple[tuple[str, ...], list[dict[str, Any]]]]:
    """Scalar facts kept as a one-row extra table (so that they reach JSON and Markdown)."""
    return {"facts": (tuple(values), [values])} if values else {}


# --------------------------------------------------------------------------------------
# Study 2: M̄ sweep
# --------------------------------------------------------------------------------------

def tde_condition(robot_cfg: RobotConfig, scenario: str, m_bar: float,
                  payload: float = 0.0) -> dict[str, float | bool]:
    """``‖I − M(q)⁻¹ M̄ I‖₂`` over the scenario's reference path with the plant's ``M(q)``."""
    q_d = scenario_reference(robot_cfg, scenario)[0]
    report = inertia_report(DeltaGeometry.from_config(robot_cfg), MassModel.from_config(robot_cfg),
                            q_d, m_bar, payload)
    return {"lambda_min": report.eig_min, "lambda_max": report.eig_max,
            "diag_min": report.diag_min, "diag_max": report.diag_max,
            "tde_norm_max": report.tde_norm_max, "met": report.condition_met}


def m_bar_study(runner: EpisodeRunner, settings: StudySettings) -> StudyResult:
    """M̄ sweep for TDCFOS and TDCIOS; verdicts with the real drive and with an ideal one."""
    scenario = settings.m_bar_scenario
    rows: list[dict[str, Any]] = []
    conditions = {m: tde_condition(runner.robot_cfg, scenario, m) for m in settings.m_bars}
    lam_min = float(next(iter(conditions.values()))["lambda_min"])
    lam_max = float(next(iter(conditions.values()))["lambda_max"])
    total = 2 * len(settings.m_bars) * len(settings.m_bar_laws)
    index = 0
    ideal: dict[tuple[str, float], EpisodeSummary] = {}
    for law in settings.m_bar_laws:
        for m_bar in settings.m_bars:
            index += 2
            s = runner.run(law, scenario, params={"m_bar": m_bar},
                           tag=f"[m_bar {index - 1}/{total}] ")
            si = runner.run(law, scenario, params={"m_bar": m_bar}, robot=_IDEAL_DRIVE,
                            tag=f"[m_bar {index}/{total}] ", label=f"m_bar={m_bar}, ideal drive")
            ideal[(law, m_bar)] = si
            cond = conditions[m_bar]
            rows.append({"law": law, "m_bar": m_bar, "m_bar_over_lambda_min": m_bar / lam_min,
                         "tde_norm_max": cond["tde_norm_max"], "tde_condition": cond["met"],
                         "verdict": s.verdict, "rmse_norm": _ok(s, s.rmse_norm),
                         "mae_max": _ok(s, s.mae_max), "tv_per_s": _ok(s, _mean(s.tv_per_s)),
                         "saturated_share": s.saturated_share,
                         "verdict_ideal_drive": si.verdict,
                         "fault_ideal_drive": _short_fault(si.fault),
                         "rmse_norm_ideal_drive": _ok(si, si.rmse_norm),
                         "tau_peak": s.tau_peak, "fault": s.fault})
    boundary_rows = []
    for law in settings.m_bar_laws:
        boundary_rows.append(_ideal_boundary(runner, settings, law, ideal, lam_min))
    limit = drive_torque_limit(runner.robot_cfg)
    notes = [
        f"Scenario {scenario[-1]}, Table 2 k_d, k_p (λ = {runner.params.lambda_order}); "
        f"M̄ = m_bar·I. Plant M(q) along the path: eigenvalues {lam_min:.4f} … {lam_max:.4f} "
        f"kg·m², so the TDE condition ‖I − M⁻¹M̄‖ < 1 holds for 0 < M̄ < 2λ_min = "
        f"{2 * lam_min:.4f} kg·m².",
        f"verdict: diverged = plant fault (joint limit, speed above "
        f"{runner.robot_cfg.joint_limits.max_velocity} rad/s, closure gap, non-finite) "
        f"or an exception, or true error |q_d − q| > {DIVERGENCE_ERROR_BOUND} rad; "
        f"saturated = commanded torque beyond the drive clamp N·K_t·i_pk = {limit:.3f} N·m on "
        f"more than {SATURATION_SHARE_BOUND:.0%} of the steps (relay limit cycle at the "
        "actuator limit); else stable. `saturated_share` is that share of steps.",
        "ideal drive: the same runs with motor.peak_current = 1e6 A and supply_voltage = "
        "1e7 V (no clamp), which exposes the small-signal stability of the loop.",
    ]
    return StudyResult("m_bar", f"M̄ sweep on {scenario}", M_BAR_COLUMNS, rows, notes,
                       {"boundary": (("law", "largest_stable", "smallest_diverged",
                                      "largest_stable_over_lambda_min", "runs"),
                                     boundary_rows),
                        **extra_json(lambda_min=lam_min, lambda_max=lam_max,
                                     tde_bound=2 * lam_min, drive_torque_limit=limit)})


def _short_fault(fault: str) -> str:
    if not fault:
        return ""
    head, _, rest = fault.partition(": ")
    return f"{head}: {rest.split(' beyond')[0]}" if rest else fault


def _ideal_boundary(runner: EpisodeRunner, settings: StudySettings, law: str,
                    ideal: Mapping[tuple[str, float], EpisodeSummary],
                    lam_min: float) -> dict[str, Any]:
    """Largest stable / smallest diverged M̄ with the ideal drive, refined geometrically."""
    grid = sorted(settings.m_bars)
    stable = [m for m in grid if ideal[(law, m)].verdict == "stable"]
    diverged = [m for m in grid if ideal[(law, m)].verdict != "stable"]
    lo = max((m for m in stable if not diverged or m < min(diverged)), default=None)
    hi = min((m for m in diverged if lo is None or m > lo), default=None)
    runs = 0
    if lo is not None and hi is not None:
        for _ in range(settings.m_bar_bisections):
            mid = math.sqrt(lo * hi)
            runs += 1
            s = runner.run(law, settings.m_bar_scenario, params={"m_bar": mid},
                           robot=_IDEAL_DRIVE, tag=f"[m_bar boundary {runs}] ",
                           label=f"m_bar={mid:.5g}, ideal drive")
            if s.verdict == "stable":
                lo = mid
            else:
                hi = mid
    return {"law": law, "largest_stable": lo, "smallest_diverged": hi,
            "largest_stable_over_lambda_min": lo / lam_min if lo else None, "runs": runs}


# --------------------------------------------------------------------------------------
# Study 3: robustness to payload and external force
# --------------------------------------------------------------------------------------

ROBUSTNESS_CASES: tuple[str, ...] = ("none", "payload_0.1kg", "payload_0.2kg",
                                     "payload_0.2kg_at_b", "force_step", "force_sine")


def robustness_disturbances(case: str, trajectory: PickAndPlaceTrajectory
                            ) -> dict[str, Any] | None:
    """The ``disturbances`` mapping of a named case (``DeltaPlant`` keys, docs/plant.md).

    * payload_0.1kg / payload_0.2kg: carried from t = 0 (plate 0.042 kg, Table 1);
    * payload_0.2kg_at_b: picked up at (b), in the middle of the dwell there;
    * force_step: 1 N along x from t = 1.0 s to the end;
    * force_sine: 1 N amplitude along y at 5 Hz from t = 0.5 s.
    """
    if case == "none":
        return None
    if case == "payload_0.1kg":
        return {"payload_mass": 0.1, "payload_time": 0.0}
    if case == "payload_0.2kg":
        return {"payload_mass": 0.2, "payload_time": 0.0}
    if case == "payload_0.2kg_at_b":
        pick = trajectory.moves[0].t_end + 0.5 * trajectory.dwell
        return {"payload_mass": 0.2, "payload_time": round(pick, 3)}
    if case == "force_step":
        return {"force": {"kind": "step", "start_time": 1.0, "end_time": None,
                          "vector": [1.0, 0.0, 0.0], "frequency": 0.0}}
    if case == "force_sine":
        return {"force": {"kind": "sine", "start_time": 0.5, "end_time": None,
                          "vector": [0.0, 1.0, 0.0], "frequency": 5.0}}
    raise StudyError(f"unknown robustness case {case!r}; valid: {', '.join(ROBUSTNESS_CASES)}")


def _reduction(base: float | None, cand: float | None) -> float | None:
    if base is None or cand is None or not base:
        return None
    return float(reduction_percent(base, cand))


def robustness_study(runner: EpisodeRunner, settings: StudySettings) -> StudyResult:
    """Payload / external force on scenario 1: per-joint RMSE, MAE, reductions."""
    scenario = settings.robustness_scenario
    trajectory = PickAndPlaceTrajectory.from_config(runner.scenarios_cfg, scenario)
    cases = list(settings.robustness_cases)
    if "none" not in cases:
        cases.insert(0, "none")
    total = len(cases) * len(settings.robustness_laws)
    index = 0
    by: dict[tuple[str, str], EpisodeSummary] = {}
    dist_of: dict[str, Any] = {}
    for case in cases:
        dist_of[case] = robustness_disturbances(case, trajectory)
        for law in settings.robustness_laws:
            index += 1
            by[(case, law)] = runner.run(law, scenario, disturbances=dist_of[case],
                                         tag=f"[robustness {index}/{total}] ",
                                         label=None if case == "none" else case)
    rows = []
    for case in cases:
        for law in settings.robustness_laws:
            s, s0 = by[(case, law)], by[("none", law)]
            row: dict[str, Any] = {"case": case, "law": law}
            for j in range(3):
                row[f"rmse_{j + 1}"] = _ok(s, float(s.rmse[j]))
            for j in range(3):
                row[f"mae_{j + 1}"] = _ok(s, float(s.mae[j]))
            change = _reduction(_ok(s0, s0.rmse_norm), _ok(s, s.rmse_norm))
            row.update({"rmse_norm": _ok(s, s.rmse_norm), "mae_max": _ok(s, s.mae_max),
                        "rmse_norm_change_pct": None if change is None else 0.0 - change,
                        "verdict": s.verdict, "fault": s.fault,
                        "disturbances": dist_of[case]})
            rows.append(row)
    reductions = []
    if "tdcfos" in settings.robustness_laws:
        for case in cases:
            c = by[(case, "tdcfos")]
            row = {"case": case}
            for base in ("tdcios", "tdc"):
                if base not in settings.robustness_laws:
                    row[f"rmse_norm_vs_{base}"] = row[f"mae_max_vs_{base}"] = None
                    continue
                b = by[(case, base)]
                row[f"rmse_norm_vs_{base}"] = _reduction(_ok(b, b.rmse_norm),
                                                         _ok(c, c.rmse_norm))
                row[f"mae_max_vs_{base}"] = _reduction(_ok(b, b.mae_max), _ok(c, c.mae_max))
                if base == "tdcios":
                    row["rmse_joint_vs_tdcios"] = " / ".join(
                        f"{_reduction(float(bj), float(cj)):.1f}"
                        for bj, cj in zip(b.rmse, c.rmse, strict=True))
            reductions.append(row)
    notes = [f"Scenario {scenario[-1]}, Table 2 gains (TDC: controller.yaml tdc_k_d, tdc_k_p). "
             "Cases: " + "; ".join(f"{c} = {json.dumps(dist_of[c])}" for c in cases) + ".",
             "`rmse_norm_change_pct`: change of the RMSE norm against the same law without "
             "disturbance (positive = worse). Reductions: (1 − TDCFOS/baseline)·100 %."]
    return StudyResult("robustness", f"Payload and external force on {scenario}",
                       ROBUSTNESS_COLUMNS, rows, notes,
                       {"reductions": (ROBUSTNESS_REDUCTION_COLUMNS, reductions)})


# --------------------------------------------------------------------------------------
# Study 4: chattering
# --------------------------------------------------------------------------------------

def chattering_study(runner: EpisodeRunner, settings: StudySettings) -> StudyResult:
    """Per law and joint: torque total variation per second and high-frequency share."""
    rows = []
    total = len(settings.chattering_scenarios) * len(settings.chattering_laws)
    index = 0
    for scenario in settings.chattering_scenarios:
        for law in settings.chattering_laws:
            index += 1
            s = runner.run(law, scenario, tag=f"[chattering {index}/{total}] ")
            for j in range(3):
                rows.append({"scenario": scenario, "law": law, "joint": j + 1,
                             "tv_per_s": float(s.tv_per_s[j]),
                             "hf_share_pct": 100.0 * float(s.hf_share[j]),
                             "hf_rms": float(s.hf_rms[j]), "tau_rms": float(s.tau_rms[j]),
                             "verdict": s.verdict})
    notes = ["Commanded torque τ (the controller's output; with Table 2 gains the drive "
             "does not clamp it). `tv_per_s` = Σ|Δτ|/T (N·m/s); `hf_share_pct` = share of "
             f"the torque's AC power above {HIGH_FREQUENCY_CUTOFF_HZ:g} Hz (numpy rfft, "
             "mean removed, no window); `hf_rms` = RMS of that part (N·m); `tau_rms` = RMS "
             "of τ (N·m)."]
    return StudyResult("chattering", "Chattering with Table 2 gains", CHATTERING_COLUMNS,
                       rows, notes)


# --------------------------------------------------------------------------------------
# Study 5: encoder resolution
# --------------------------------------------------------------------------------------

def encoder_study(runner: EpisodeRunner, settings: StudySettings) -> StudyResult:
    """RMSE norm against encoder counts per motor revolution (quantisation floor)."""
    ratio = runner.robot_cfg.gear.ratio
    rows = []
    total = len(settings.encoder_counts) * len(settings.encoder_laws)
    index = 0
    for counts in settings.encoder_counts:
        resolution = 2.0 * math.pi / (int(counts) * ratio)
        for law in settings.encoder_laws:
            index += 1
            s = runner.run(law, settings.encoder_scenario,
                           robot={"encoder.counts_per_rev": int(counts)},
                           tag=f"[encoder {index}/{total}] ")
            rows.append({"counts_per_rev": int(counts), "resolution": resolution, "law": law,
                         "rmse_norm": _ok(s, s.rmse_norm),
                         "rmse_norm_true": _ok(s, s.rmse_true_norm),
                         "mae_max": _ok(s, s.mae_max),
                         "rmse_over_resolution": _ok(s, s.rmse_norm / resolution),
                         "tv_per_s": _ok(s, _mean(s.tv_per_s)), "verdict": s.verdict,
                         "fault": s.fault})
    notes = [f"Scenario {settings.encoder_scenario[-1]}, Table 2 gains; encoder on the motor "
             f"shaft, joint resolution = 2π/(counts·{ratio:g}). `rmse_norm` from the measured "
             "(quantised) angles as in Tables 3/4, `rmse_norm_true` from the true angles."]
    return StudyResult("encoder", f"Encoder resolution on {settings.encoder_scenario}",
                       ENCODER_COLUMNS, rows, notes)


STUDIES: dict[str, Callable[[EpisodeRunner, StudySettings], StudyResult]] = {
    "gl_memory": gl_memory_study,
    "m_bar": m_bar_study,
    "robustness": robustness_study,
    "chattering": chattering_study,
    "encoder": encoder_study,
}


# --------------------------------------------------------------------------------------
# Markdown
# --------------------------------------------------------------------------------------

_HEADERS = {
    "scenario": "scenario", "gl_memory": "N", "window_s": "window (s)",
    "rmse_norm": "RMSE norm (rad)", "mae_max": "MAE max (rad)",
    "tv_per_s": "TV (N·m/s)", "us_per_step": "µs/step", "law": "law", "m_bar": "M̄ (kg·m²)",
    "m_bar_over_lambda_min": "M̄/λmin", "tde_norm_max": "max‖I−M⁻¹M̄‖",
    "tde_condition": "TDE cond.", "verdict": "verdict", "saturated_share": "sat. share",
    "verdict_ideal_drive": "ideal drive", "fault_ideal_drive": "ideal-drive fault",
    "case": "case", "rmse_norm_change_pct": "Δ RMSE norm (%)", "joint": "joint",
    "hf_share_pct": f"power >{HIGH_FREQUENCY_CUTOFF_HZ:g} Hz (%)",
    "hf_rms": f"RMS >{HIGH_FREQUENCY_CUTOFF_HZ:g} Hz (N·m)", "tau_rms": "τ RMS (N·m)",
    "counts_per_rev": "counts/rev", "resolution": "Δq (rad)",
    "rmse_norm_true": "RMSE norm true (rad)", "rmse_over_resolution": "RMSE/Δq",
    "rmse_norm_vs_tdcios": "RMSE norm vs TDCIOS (%)", "mae_max_vs_tdcios": "MAE max vs TDCIOS (%)",
    "rmse_joint_vs_tdcios": "RMSE per joint vs TDCIOS (%)",
    "rmse_norm_vs_tdc": "RMSE norm vs TDC (%)", "mae_max_vs_tdc": "MAE max vs TDC (%)",
    "k_p": "k_p (rad/s²)", "scenario1_verdict": "scenario 1", "scenario2_verdict": "scenario 2",
    "scenario1_error": "sc. 1 max error (rad)", "scenario2_error": "sc. 2 max error (rad)",
    "dc_gain": "k_d·DC(D^1+λ) (1/s²)", "hold_bound": "hold bound k_p/DC (rad)",
    "verdict_long_rest": "verdict, long rest", "error_long_rest": "max error, long rest (rad)",
    "largest_stable": "largest stable M̄", "smallest_diverged": "smallest unstable M̄",
    "largest_stable_over_lambda_min": "largest stable M̄/λmin", "runs": "bisection runs",
    **{f"rmse_{j}": f"RMSE {j}" for j in (1, 2, 3)}, **{f"mae_{j}": f"MAE {j}" for j in (1, 2, 3)},
}


def _cell(key: str, value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "met" if value else "NOT met"
    if key == "law":
        return LAW_TITLES.get(value, value)
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, float):
        if not math.isfinite(value):
            return "–"
        if key.endswith("_pct") or "_vs_" in key:
            return f"{value:.1f}"
        if key == "saturated_share":
            return f"{value:.1%}"
        if key in ("tv_per_s", "us_per_step"):
            return f"{value:.1f}" if key == "us_per_step" else f"{value:.0f}"
        return f"{value:.4g}"
    return str(value)


def markdown_table(columns: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> str:
    """A Markdown table of ``rows`` (dicts) in the order of ``columns``."""
    def escape(text: str) -> str:
        return text.replace("|", "\\|")

    lines = ["| " + " | ".join(escape(_HEADERS.get(c, c)) for c in columns) + " |",
             "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(escape(_cell(c, row.get(c))) for c in columns) + " |"
              for row in rows]
    return "\n".join(lines)


def format_study(result: StudyResult) -> str:
    out = [f"### {result.title}", "", markdown_table(result.columns, result.rows), ""]
    for name, (columns, rows) in result.tables.items():
        if name == "facts":
            continue
        out += [f"{name}:", "", markdown_table(columns, rows), ""]
    out += [f"- {note}" for note in result.notes]
    out.append("")
    return "\n".join(out)


# --------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------

def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, run_dir: Path, name: str) -> str:
    path = run_dir / name
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return name


def plot_study(result: StudyResult, run_dir: Path) -> list[str]:
    """PNG figure(s) of a study into ``run_dir``; returns the file names."""
    plt = _pyplot()
    rows = result.rows
    if result.name == "gl_memory":
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
        for scenario in sorted({r["scenario"] for r in rows}):
            sel = [r for r in rows if r["scenario"] == scenario]
            n = [r["gl_memory"] for r in sel]
            axes[0].plot(n, [r["rmse_norm"] for r in sel], "o-", label=scenario)
            axes[1].plot(n, [r["tv_per_s"] for r in sel], "o-", label=scenario)
        sel = [r for r in rows if r["scenario"] == rows[0]["scenario"]]
        axes[2].plot([r["gl_memory"] for r in sel], [r["us_per_step"] for r in sel], "o-k")
        for ax, label in zip(axes, ("RMSE norm (rad)", "torque TV (N·m/s)", "µs per step"),
                             strict=True):
            ax.set_xscale("log")
            ax.set_xlabel("GL memory N")
            ax.set_ylabel(label)
            ax.grid(True, which="both", alpha=0.3)
        axes[0].set_yscale("log")
        axes[0].legend()
        fig.suptitle("TDCFOS: GL memory (0.2 s rest after the path)")
        return [_save(fig, run_dir, "gl_memory.png")]
    if result.name == "m_bar":
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
        facts = result.tables["facts"][1][0]
        markers = {"stable": "o", "saturated": "s", "diverged": "x"}
        for law in sorted({r["law"] for r in rows}):
            sel = [r for r in rows if r["law"] == law]
            m = [r["m_bar"] for r in sel]
            (line,) = axes[0].plot(m, [r["rmse_norm"] for r in sel], "-",
                                   label=LAW_TITLES[law])
            axes[1].plot(m, [r["saturated_share"] * 100 for r in sel], "-",
                         color=line.get_color(), label=LAW_TITLES[law])
            for r in sel:
                if r["rmse_norm"] is not None:
                    axes[0].plot(r["m_bar"], r["rmse_norm"], markers[r["verdict"]],
                                 color=line.get_color())
            bound = [b for b in result.tables["boundary"][1] if b["law"] == law]
            if bound and bound[0]["largest_stable"]:
                for ax in axes:
                    ax.axvline(bound[0]["largest_stable"], color=line.get_color(), ls=":",
                               lw=1)
        for ax, label in zip(axes, ("RMSE norm (rad), real drive",
                                    "steps beyond the drive clamp (%)"), strict=True):
            ax.axvline(facts["tde_bound"], color="r", ls="--", lw=1)
            ax.axvline(0.001, color="grey", ls="-", lw=0.8)
            ax.set_xscale("log")
            ax.set_xlabel("M̄ (kg·m²)  [red: 2λmin, grey: Table 2, dotted: ideal-drive limit]")
            ax.set_ylabel(label)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
        fig.suptitle("M̄ sweep (o stable, s saturated, x diverged)")
        return [_save(fig, run_dir, "m_bar.png")]
    if result.name == "robustness":
        cases = list(dict.fromkeys(r["case"] for r in rows))
        laws = list(dict.fromkeys(r["law"] for r in rows))
        fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
        width = 0.8 / len(laws)
        x = np.arange(len(cases))
        for i, law in enumerate(laws):
            for ax, key in zip(axes, ("rmse_norm", "mae_max"), strict=True):
                values = [next(r[key] for r in rows if r["case"] == c and r["law"] == law)
                          for c in cases]
                ax.bar(x + (i - (len(laws) - 1) / 2) * width,
                       [np.nan if v is None else v for v in values], width,
                       label=LAW_TITLES[law])
        for ax, label in zip(axes, ("RMSE norm (rad)", "MAE max (rad)"), strict=True):
            ax.set_xticks(x, cases, rotation=20, fontsize=8)
            ax.set_ylabel(label)
            ax.grid(True, axis="y", alpha=0.3)
            ax.legend(fontsize=8)
        fig.suptitle("Robustness (scenario 1)")
        return [_save(fig, run_dir, "robustness.png")]
    if result.name == "chattering":
        names = []
        for scenario in dict.fromkeys(r["scenario"] for r in rows):
            sel = [r for r in rows if r["scenario"] == scenario]
            laws = list(dict.fromkeys(r["law"] for r in sel))
            fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
            width = 0.8 / len(laws)
            x = np.arange(3)
            for i, law in enumerate(laws):
                for ax, key in zip(axes, ("tv_per_s", "hf_share_pct"), strict=True):
                    values = [r[key] for r in sel if r["law"] == law]
                    ax.bar(x + (i - (len(laws) - 1) / 2) * width, values, width,
                           label=LAW_TITLES[law])
            for ax, label in zip(axes, ("torque TV (N·m/s)",
                                        f"power above {HIGH_FREQUENCY_CUTOFF_HZ:g} Hz (%)"),
                                 strict=True):
                ax.set_xticks(x, ["joint 1", "joint 2", "joint 3"])
                ax.set_ylabel(label)
                ax.grid(True, axis="y", alpha=0.3)
                ax.legend(fontsize=8)
            fig.suptitle(f"Chattering, Table 2 gains, {scenario}")
            names.append(_save(fig, run_dir, f"chattering_{scenario}.png"))
        return names
    if result.name == "encoder":
        fig, ax = plt.subplots(figsize=(6, 3.8))
        for law in dict.fromkeys(r["law"] for r in rows):
            sel = [r for r in rows if r["law"] == law]
            c = [r["counts_per_rev"] for r in sel]
            (line,) = ax.plot(c, [r["rmse_norm"] for r in sel], "o-", label=f"{LAW_TITLES[law]}")
            ax.plot(c, [r["rmse_norm_true"] for r in sel], "o--", color=line.get_color(),
                    label=f"{LAW_TITLES[law]} (true)")
        sel = [r for r in rows if r["law"] == rows[0]["law"]]
        ax.plot([r["counts_per_rev"] for r in sel], [r["resolution"] for r in sel], ":k",
                label="Δq")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("encoder counts per motor revolution")
        ax.set_ylabel("RMSE norm (rad)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
        fig.suptitle("Encoder resolution (scenario 1)")
        return [_save(fig, run_dir, "encoder.png")]
    return []


# --------------------------------------------------------------------------------------
# Driver and CLI
# --------------------------------------------------------------------------------------

def run_studies(names: Sequence[str] = STUDY_NAMES, settings: StudySettings | None = None,
                runner: EpisodeRunner | None = None,
                log: Callable[[str], None] | None = print) -> dict[str, StudyResult]:
    """Run the named studies in order with one shared (cached) :class:`EpisodeRunner`."""
    unknown = [n for n in names if n not in STUDIES]
    if unknown or not names:
        raise StudyError(f"unknown or no studies {unknown}; valid: {', '.join(STUDY_NAMES)}")
    settings = settings or StudySettings.full()
    runner = runner or EpisodeRunner(log=log)
    results: dict[str, StudyResult] = {}
    for i, name in enumerate(names, start=1):
        if log:
            log(f"[study {i}/{len(names)}] {name} ...")
        started = time.perf_counter()
        result = STUDIES[name](runner, settings)
        result.wall_s = time.perf_counter() - started
        results[name] = result
        if log:
            log(f"[study {i}/{len(names)}] {name}: done in {result.wall_s:.1f} s")
    return results


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m delta_experiment.studies",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true",
                        help="smaller grids, no boundary bisection (about a minute)")
    parser.add_argument("--studies", nargs="+", default=list(STUDY_NAMES), choices=STUDY_NAMES)
    parser.add_argument("--out", default="runs", help="parent folder of the run folder")
    parser.add_argument("--seed", type=int, default=0, help="plant noise seed")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="stop each episode after this many 1 ms steps (smoke tests)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    settings = StudySettings.quick() if args.quick else StudySettings.full()
    started = time.perf_counter()
    runner = EpisodeRunner(seed=args.seed, max_steps=args.max_steps)
    results = run_studies(args.studies, settings, runner)
    run_dir = new_run_dir(args.out, "studies")
    if not args.no_figures:
        for result in results.values():
            result.figures = plot_study(result, run_dir)
    wall = time.perf_counter() - started
    command = "python -m delta_experiment.studies " + " ".join(argv if argv is not None
                                                                else sys.argv[1:])
    header = [f"Command: `{command.strip()}`",
              f"Date: {dt.datetime.now().isoformat(timespec='seconds')}; machine: "
              f"{os.cpu_count()} cores, {platform.machine()}, Python "
              f"{platform.python_version()}; {runner.episodes_run} episodes, "
              f"{runner.sim_steps} simulated steps in {wall:.1f} s "
              f"({runner.sim_steps / wall:.0f} steps/s incl. benchmarks and figures)", ""]
    text = "\n".join(header) + "\n" + "\n".join(format_study(r) for r in results.values())
    payload = {"command": command.strip(), "date": dt.datetime.now().isoformat(timespec="seconds"),
               "machine": {"cores": os.cpu_count(), "arch": platform.machine(),
                           "python": platform.python_version()},
               "quick": args.quick, "seed": args.seed, "max_steps": args.max_steps,
               "settings": dataclasses.asdict(settings), "wall_s": wall,
               "episodes": runner.episodes_run, "sim_steps": runner.sim_steps,
               "criteria": {"divergence_error_bound_rad": DIVERGENCE_ERROR_BOUND,
                            "saturation_share_bound": SATURATION_SHARE_BOUND,
                            "high_frequency_cutoff_hz": HIGH_FREQUENCY_CUTOFF_HZ},
               "studies": {name: r.to_json() for name, r in results.items()}}
    (run_dir / "studies.json").write_text(json.dumps(payload, indent=2, default=_jsonable))
    (run_dir / "studies.md").write_text(text)
    print()
    print(text)
    print(f"Run folder: {run_dir}")
    return 0


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)


if __name__ == "__main__":
    sys.exit(main())
