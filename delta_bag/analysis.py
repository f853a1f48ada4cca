"""Offline analysis of recorded runs: tracking error tables as in the paper (Tables 3, 4).

For each bag, :func:`load_run` pairs every ``/joint_states`` sample with the
``/reference`` point of the *same header stamp* (never by arrival order: the reference
is published ahead of the state it belongs to, and a lost sample would shift every pair
after it), and collects the control torque (``/effort_command``, else the applied torque
in ``/joint_states.effort``) and the plate paths (``/platform_pose``, ``/reference_pose``).

:func:`analyse` computes, per run, the per-joint RMSE and MAE (the paper's *maximum*
absolute error) of ``e = q_d - q`` with :func:`delta_control.metrics.tracking_metrics`,
the paper's aggregates (Euclidean norm of the joint RMSEs, largest joint MAE; see
READING-NOTES.md), the chattering figure (total variation of the torque per second), and
the reductions ``(1 - candidate / baseline) * 100`` of every run against the baseline of
its scenario. :func:`markdown_report`, :func:`csv_rows` and :func:`json_report` give the
tables. No rclpy import here.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from delta_bag import topics as graph
from delta_bag.bagio import Bag, open_bag
from delta_bag.errors import (
    BagError,
    BagFormatError,
    ForeignRobotError,
    MissingTopicError,
    WrongTypeError,
)
from delta_common.cdr import CdrError, decode_columns
from delta_common.timebase import NS_PER_S, stamp_to_seconds

try:  # the project's metrics (Tables 3-4 definitions); same API as the fallback below
    from delta_control.metrics import (
        MetricsError,
        TrackingMetrics,
        chattering_total_variation,
        reduction_percent,
        tracking_metrics,
    )
except ImportError:  # pragma: no cover - delta_control not installed
    MetricsError = ValueError  # type: ignore[misc,assignment]

    @dataclass(frozen=True)
    class TrackingMetrics:  # type: ignore[no-redef]
        """Per-joint RMSE and MAE (max abs error) and the paper's aggregates."""

        rmse: np.ndarray
        mae: np.ndarray
        rmse_norm: float
        mae_max: float

    def tracking_metrics(q_d: Any, q: Any) -> TrackingMetrics:  # type: ignore[misc]
        """RMSE and MAE per joint of ``e = q_d - q``."""
        e = np.asarray(q_d, dtype=float) - np.asarray(q, dtype=float)
        rmse = np.sqrt(np.mean(e * e, axis=0))
        mae = np.max(np.abs(e), axis=0)
        return TrackingMetrics(rmse, mae, float(np.linalg.norm(rmse)), float(np.max(mae)))

    def reduction_percent(baseline: Any, candidate: Any) -> Any:  # type: ignore[misc]
        """``(1 - candidate / baseline) * 100``."""
        return (1.0 - np.asarray(candidate, float) / np.asarray(baseline, float)) * 100.0

    def chattering_total_variation(tau: Any, period: float) -> np.ndarray:  # type: ignore[misc]
        """``Σ|Δτ| / ((n-1) h)`` per joint."""
        tau = np.asarray(tau, dtype=float)
        return np.sum(np.abs(np.diff(tau, axis=0)), axis=0) / ((tau.shape[0] - 1) * period)


#: Window of the time-resolved chattering curve (figure), seconds.
CHATTER_WINDOW_S = 0.1
JOINTS = graph.N_JOINTS


@dataclass
class RunSeries:
    """The time series of one bag that the tables and figures need."""

    path: Path
    label: str
    scenario: str
    law: str
    stamps_ns: np.ndarray
    q_d: np.ndarray
    q: np.ndarray
    unpaired_states: int = 0
    unpaired_references: int = 0
    duplicate_stamps: int = 0
    torque_stamps_ns: np.ndarray | None = None
    torque: np.ndarray | None = None
    torque_source: str = ""
    plate_stamps_ns: np.ndarray | None = None
    plate: np.ndarray | None = None
    plate_ref_stamps_ns: np.ndarray | None = None
    plate_ref: np.ndarray | None = None
    start_ns: int = 0

    def seconds(self, stamps_ns: np.ndarray) -> np.ndarray:
        """Seconds since the first paired sample (the time axis of every figure)."""
        return stamp_to_seconds(np.asarray(stamps_ns, dtype=np.int64) - self.start_ns)

    @property
    def error(self) -> np.ndarray:
        """Tracking error ``e = q_d - q`` per paired sample, rad."""
        return self.q_d - self.q


def _stamps(cols: Any, prefix: str = "header.stamp.") -> np.ndarray:
    sec = cols.numeric[prefix + "sec"].astype(np.int64)
    nanosec = cols.numeric[prefix + "nanosec"].astype(np.int64)
    return sec * NS_PER_S + nanosec


def _decode(bag: Bag, raw: Any, numeric: Sequence[str], strings: Sequence[str] = ()) -> Any:
    try:
        return decode_columns(raw.block, raw.msgtype, bag.typestore, numeric, strings)
    except CdrError as exc:
        raise WrongTypeError(f"bag {bag.path}: topic {raw.name}: {exc}") from None


def _finite(bag: Bag, topic: str, what: str, values: np.ndarray) -> None:
    bad = ~np.isfinite(values)
    if np.any(bad):
        row = int(np.argwhere(bad)[0][0])
        raise BagFormatError(
            f"bag {bag.path}: topic {topic}: {what} is NaN or infinite (message {row})"
        )


def split_label(label: str) -> tuple[str, str]:
    """``scenario1_tdcfos`` or ``scenario1/tdcfos`` -> ``("scenario1", "tdcfos")``; a label
    without a separator is a law name with no scenario."""
    for sep in ("/", "_"):
        if sep in label:
            scenario, _, law = label.rpartition(sep)
            if scenario and law:
                return scenario, law
    return "", label


def _names(bag: Bag, path: Path, scenario: str | None, law: str | None,
           label: str | None) -> tuple[str, str, str]:
    name_scenario, name_law = split_label(bag.name)
    meta_scenario = bag.custom_data.get(graph.META_SCENARIO, "")
    meta_law = bag.custom_data.get(graph.META_LAW, "")
    if label:
        label_scenario, label_law = split_label(label)
        scenario = scenario or label_scenario
        law = law or label_law
    scenario = scenario or meta_scenario or name_scenario or "run"
    law = law or meta_law or name_law or bag.name
    return scenario, law, law


def _per_joint(values: np.ndarray, path: Path, whose: str, what: str) -> np.ndarray:
    """``values`` if it holds one column per joint of this robot, else
    :class:`ForeignRobotError` ("<whose> <n> <what>, this robot has 3")."""
    if values.ndim != 2 or values.shape[1] != JOINTS:
        count = values.shape[-1] if values.ndim == 2 else 0
        raise ForeignRobotError(f"bag {path}: {whose} {count} {what}, this robot has {JOINTS}")
    return values


def _check_robot(bag: Bag, names: list[list[str]], topic: str) -> None:
    robot = bag.custom_data.get(graph.META_ROBOT)
    if robot is not None and robot != graph.ROBOT_ID:
        raise ForeignRobotError(f"bag {bag.path} was recorded on robot '{robot}', "
                                f"not {graph.ROBOT_ID}")
    for row in names:
        if tuple(row) != graph.JOINT_NAMES:
            shown = ", ".join(row) if row else "none"
            raise ForeignRobotError(
                f"bag {bag.path}: {topic} names joints ({shown}), this robot has "
                f"{', '.join(graph.JOINT_NAMES)}: a bag of another robot?"
            )


def _joint_names(bag: Bag, raw: Any, field_name: str) -> list[list[str]]:
    """The distinct joint-name lists of a topic (first message of each layout + checks)."""
    first = bag.typestore.deserialize_cdr(raw.block.message(0), raw.msgtype)
    count = len(getattr(first, field_name))
    if count != JOINTS:
        return [list(getattr(first, field_name))]
    cols = _decode(bag, raw, [], [f"{field_name}[{i}]" for i in range(JOINTS)])
    rows = list(zip(*(cols.strings[f"{field_name}[{i}]"] for i in range(JOINTS)), strict=True))
    return [list(r) for r in dict.fromkeys(rows)]


def load_run(
    path: str | os.PathLike[str],
    *,
    label: str | None = None,
    scenario: str | None = None,
    law: str | None = None,
) -> RunSeries:
    """Read one bag; :class:`BagError` (one line) for anything that makes it unusable."""
    path = Path(path)
    with open_bag(path) as bag:
        bag.require(graph.JOINT_STATES, graph.JOINT_STATE_TYPE)
        bag.require(graph.REFERENCE, graph.TRAJECTORY_TYPE)
        optional = []
        for topic, msgtype in ((graph.EFFORT_COMMAND, graph.JOINT_STATE_TYPE),
                               (graph.PLATFORM_POSE, graph.POINT_STAMPED_TYPE),
                               (graph.REFERENCE_POSE, graph.POINT_STAMPED_TYPE)):
            info = bag.topics.get(topic)
            if info is not None and info.count > 0:
                bag.require(topic, msgtype)
                optional.append(topic)
        raw = bag.read_raw([graph.JOINT_STATES, graph.REFERENCE, *optional])
        js, ref = raw[graph.JOINT_STATES], raw[graph.REFERENCE]
        if not len(js) or not len(ref):
            empty = graph.JOINT_STATES if not len(js) else graph.REFERENCE
            raise MissingTopicError(f"bag {path}: topic {empty} has no messages")
        try:
            _check_robot(bag, _joint_names(bag, js, "name"), graph.JOINT_STATES)
        except BagError:
            raise
        except Exception as exc:
            raise WrongTypeError(f"bag {path}: {graph.JOINT_STATES}: {exc}") from None
        js_cols = _decode(bag, js, ["header.stamp.sec", "header.stamp.nanosec", "position",
                                    "effort"])
        position = _per_joint(js_cols.numeric["position"], path,
                              f"{graph.JOINT_STATES} has", "positions per sample")
        _finite(bag, graph.JOINT_STATES, "position", position)
        try:
            ref_cols = _decode(bag, ref, ["header.stamp.sec", "header.stamp.nanosec",
                                          "points[0].positions"])
        except WrongTypeError as exc:
            if "no field points[0]" in str(exc):
                raise WrongTypeError(f"bag {path}: {graph.REFERENCE} has a message without "
                                     "a trajectory point") from None
            raise
        q_d_all = _per_joint(ref_cols.numeric["points[0].positions"], path,
                             f"{graph.REFERENCE} points have", "positions")
        _finite(bag, graph.REFERENCE, "positions", q_d_all)
        js_stamps = _stamps(js_cols)
        ref_stamps = _stamps(ref_cols)
        unique_js, first_js = np.unique(js_stamps, return_index=True)
        _, first_ref = np.unique(ref_stamps, return_index=True)
        common, ia, ib = np.intersect1d(js_stamps[first_js], ref_stamps[first_ref],
                                        assume_unique=True, return_indices=True)
        if common.size == 0:
            raise BagFormatError(f"bag {path}: no {graph.JOINT_STATES} sample has a "
                                 f"{graph.REFERENCE} point of the same stamp")
        i_js, i_ref = first_js[ia], first_ref[ib]
        scen, lw, lab = _names(bag, path, scenario, law, label)
        series = RunSeries(
            path=path, label=lab, scenario=scen, law=lw, stamps_ns=common,
            q_d=q_d_all[i_ref], q=position[i_js],
            unpaired_states=int(unique_js.size - common.size),
            unpaired_references=int(first_ref.size - common.size),
            duplicate_stamps=int(js_stamps.size - unique_js.size),
            start_ns=int(common[0]),
        )
        if graph.EFFORT_COMMAND in optional:
            cmd = _decode(bag, raw[graph.EFFORT_COMMAND],
                          ["header.stamp.sec", "header.stamp.nanosec", "effort"])
            effort = cmd.numeric["effort"]
            if effort.ndim == 2 and effort.shape[1] == JOINTS:
                _finite(bag, graph.EFFORT_COMMAND, "effort", effort)
                stamps = _stamps(cmd)
                order = np.argsort(stamps, kind="stable")
                series.torque_stamps_ns, series.torque = stamps[order], effort[order]
                series.torque_source = f"{graph.EFFORT_COMMAND} (commanded)"
        if series.torque is None:
            effort = js_cols.numeric["effort"]
            if effort.ndim == 2 and effort.shape[1] == JOINTS:
                _finite(bag, graph.JOINT_STATES, "effort", effort)
                series.torque_stamps_ns, series.torque = js_stamps[i_js], effort[i_js]
                series.torque_source = f"{graph.JOINT_STATES} effort (applied)"
        for topic, attr in ((graph.PLATFORM_POSE, "plate"), (graph.REFERENCE_POSE, "plate_ref")):
            if topic in optional:
                cols = _decode(bag, raw[topic], ["header.stamp.sec", "header.stamp.nanosec",
                                                 "point.x", "point.y", "point.z"])
                xyz = np.stack([cols.numeric[f"point.{c}"] for c in "xyz"], axis=1)
                _finite(bag, topic, "point", xyz)
                stamps = _stamps(cols)
                order = np.argsort(stamps, kind="stable")
                setattr(series, attr, xyz[order])
                setattr(series, f"{attr}_stamps_ns", stamps[order])
    return series


@dataclass
class RunResult:
    """Metrics of one run."""

    series: RunSeries
    metrics: Any
    chattering: np.ndarray | None
    period_s: float

    @property
    def label(self) -> str:
        """The run's name in tables and legends."""
        return self.series.label


@dataclass
class ScenarioTable:
    """Runs of one scenario and their reductions against the scenario's baseline."""

    scenario: str
    baseline: RunResult
    runs: list[RunResult] = field(default_factory=list)
    reductions: dict[str, dict[str, Any]] = field(default_factory=dict)


def _period_s(stamps_ns: np.ndarray) -> float:
    if stamps_ns.size < 2:
        return 1e-3
    steps = np.diff(stamps_ns)
    positive = steps[steps > 0]
    return float(np.median(positive)) / NS_PER_S if positive.size else 1e-3


def chattering_curve(result: RunResult, window_s: float = CHATTER_WINDOW_S
                     ) -> tuple[np.ndarray, np.ndarray] | None:
    """Time-resolved chattering: ``Σ|Δτ|`` over a sliding ``window_s`` divided by it
    (N·m/s), per joint; ``(t, values (n, 3))`` or None without torque."""
    s = result.series
    if s.torque is None or s.torque_stamps_ns is None or s.torque.shape[0] < 3:
        return None
    steps = np.abs(np.diff(s.torque, axis=0))
    width = max(1, round(window_s / result.period_s))
    csum = np.concatenate([np.zeros((1, steps.shape[1])), np.cumsum(steps, axis=0)])
    if steps.shape[0] < width:
        width = steps.shape[0]
    rate = (csum[width:] - csum[:-width]) / (width * result.period_s)
    t = s.seconds(s.torque_stamps_ns[width:])
    return t, rate


def evaluate(series: RunSeries) -> RunResult:
    """Metrics of one run; :class:`BagFormatError` if they cannot be computed."""
    try:
        metrics = tracking_metrics(series.q_d, series.q)
        chatter = None
        period = _period_s(series.stamps_ns)
        if series.torque is not None and series.torque.shape[0] >= 2:
            period_tau = _period_s(series.torque_stamps_ns)
            chatter = np.asarray(chattering_total_variation(series.torque, period_tau))
            period = period_tau
    except MetricsError as exc:
        raise BagFormatError(f"bag {series.path}: {exc}") from None
    return RunResult(series, metrics, chatter, period)


def analyse(
    paths: Sequence[str | os.PathLike[str]],
    labels: Sequence[str] | None = None,
    baseline_law: str | None = None,
) -> list[ScenarioTable]:
    """Load and evaluate every bag; group by scenario (first appearance order); the
    baseline of a scenario is its run of law ``baseline_law``, else its first run."""
    labels = list(labels or [])
    if len(labels) > len(paths):
        raise BagError(f"{len(labels)} labels given for {len(paths)} bags")
    results = [
        evaluate(load_run(p, label=labels[i] if i < len(labels) else None))
        for i, p in enumerate(paths)
    ]
    seen: set[tuple[str, str]] = set()
    for r in results:
        key = (r.series.scenario, r.label)
        if key in seen:
            r.series.label = f"{r.label} ({r.series.path.name})"
        seen.add((r.series.scenario, r.series.label))
    tables: dict[str, ScenarioTable] = {}
    for r in results:
        table = tables.get(r.series.scenario)
        if table is None:
            table = tables[r.series.scenario] = ScenarioTable(r.series.scenario, r)
        table.runs.append(r)
    for table in tables.values():
        if baseline_law is not None:
            chosen = [r for r in table.runs if r.series.law == baseline_law]
            if not chosen:
                raise BagError(f"no run of law '{baseline_law}' in scenario {table.scenario}")
            table.baseline = chosen[0]
        base = table.baseline.metrics
        for r in table.runs:
            if r is table.baseline:
                continue
            m = r.metrics
            try:
                table.reductions[r.label] = {
                    "rmse": np.asarray(reduction_percent(base.rmse, m.rmse)),
                    "mae": np.asarray(reduction_percent(base.mae, m.mae)),
                    "rmse_norm": float(reduction_percent(base.rmse_norm, m.rmse_norm)),
                    "mae_max": float(reduction_percent(base.mae_max, m.mae_max)),
                }
            except MetricsError as exc:
                raise BagError(f"cannot compare {r.label} with baseline "
                               f"{table.baseline.label}: {exc}") from None
    return list(tables.values())


# -- reports ---------------------------------------------------------------------------------
def _f(value: float) -> str:
    return f"{value:.4g}"


def _pct(value: float) -> str:
    return f"{value:.1f}"


def markdown_report(tables: Sequence[ScenarioTable]) -> str:
    """Tables 3/4 layout: per joint, RMSE and MAE of every law, then the reductions."""
    lines: list[str] = []
    for table in tables:
        runs = table.runs
        others = [r for r in runs if r is not table.baseline]
        lines.append(f"## {table.scenario} (baseline: {table.baseline.label})")
        lines.append("")
        head = ["joint"]
        head += [f"RMSE {r.label} (rad)" for r in runs]
        head += [f"MAE {r.label} (rad)" for r in runs]
        head += [f"RMSE reduction {r.label} (%)" for r in others]
        head += [f"MAE reduction {r.label} (%)" for r in others]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        for j in range(JOINTS):
            row = [str(j + 1)]
            row += [_f(r.metrics.rmse[j]) for r in runs]
            row += [_f(r.metrics.mae[j]) for r in runs]
            row += [_pct(table.reductions[r.label]["rmse"][j]) for r in others]
            row += [_pct(table.reductions[r.label]["mae"][j]) for r in others]
            lines.append("| " + " | ".join(row) + " |")
        row = ["all (‖RMSE‖₂, max MAE)"]
        row += [_f(r.metrics.rmse_norm) for r in runs]
        row += [_f(r.metrics.mae_max) for r in runs]
        row += [_pct(table.reductions[r.label]["rmse_norm"]) for r in others]
        row += [_pct(table.reductions[r.label]["mae_max"]) for r in others]
        lines.append("| " + " | ".join(row) + " |")
        lines.append("")
        if any(r.chattering is not None for r in runs):
            lines.append("Chattering: total variation of the control torque per second "
                         "(N·m/s)")
            lines.append("")
            lines.append("| joint | " + " | ".join(r.label for r in runs) + " |")
            lines.append("|---|" + "---|" * len(runs))
            for j in range(JOINTS):
                cells = [_f(r.chattering[j]) if r.chattering is not None else "n/a"
                         for r in runs]
                lines.append(f"| {j + 1} | " + " | ".join(cells) + " |")
            lines.append("")
        for r in runs:
            s = r.series
            span = stamp_to_seconds(int(s.stamps_ns[-1] - s.stamps_ns[0]))
            notes = [f"{s.stamps_ns.size} paired samples over {span:.3f} s"]
            if s.unpaired_states:
                notes.append(f"{s.unpaired_states} states without reference")
            if s.unpaired_references:
                notes.append(f"{s.unpaired_references} references without state")
            if s.duplicate_stamps:
                notes.append(f"{s.duplicate_stamps} duplicate state stamps ignored")
            torque = s.torque_source or "no torque recorded"
            lines.append(f"- {r.label}: {s.path}: {', '.join(notes)}; torque from {torque}")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


CSV_FIELDS = (
    "scenario", "law", "label", "bag", "baseline", "joint", "rmse_rad", "mae_rad",
    "rmse_reduction_pct", "mae_reduction_pct", "chattering_nm_per_s", "samples",
)


def csv_rows(tables: Sequence[ScenarioTable]) -> list[dict[str, Any]]:
    """One row per run and joint (1..3) plus one ``all`` row (‖RMSE‖₂, max MAE)."""
    rows: list[dict[str, Any]] = []
    for table in tables:
        for r in table.runs:
            red = table.reductions.get(r.label)
            for j in [*range(JOINTS), None]:
                rows.append({
                    "scenario": table.scenario, "law": r.series.law, "label": r.label,
                    "bag": str(r.series.path), "baseline": table.baseline.label,
                    "joint": "all" if j is None else j + 1,
                    "rmse_rad": r.metrics.rmse_norm if j is None else float(r.metrics.rmse[j]),
                    "mae_rad": r.metrics.mae_max if j is None else float(r.metrics.mae[j]),
                    "rmse_reduction_pct": "" if red is None else (
                        red["rmse_norm"] if j is None else float(red["rmse"][j])),
                    "mae_reduction_pct": "" if red is None else (
                        red["mae_max"] if j is None else float(red["mae"][j])),
                    "chattering_nm_per_s": "" if r.chattering is None else (
                        float(np.sum(r.chattering)) if j is None else float(r.chattering[j])),
                    "samples": int(r.series.stamps_ns.size),
                })
    return rows


def json_report(tables: Sequence[ScenarioTable]) -> dict[str, Any]:
    """Everything of the tables as plain JSON values."""
    out: dict[str, Any] = {"units": {"rmse": "rad", "mae": "rad", "chattering": "N*m/s",
                                     "reduction": "%"},
                           "aggregates": {"rmse_norm": "Euclidean norm of the joint RMSEs",
                                          "mae_max": "largest joint MAE (max abs error)"},
                           "scenarios": []}
    for table in tables:
        runs = []
        for r in table.runs:
            s = r.series
            red = table.reductions.get(r.label)
            runs.append({
                "label": r.label, "law": s.law, "bag": str(s.path),
                "samples": int(s.stamps_ns.size), "unpaired_states": s.unpaired_states,
                "unpaired_references": s.unpaired_references,
                "duplicate_stamps": s.duplicate_stamps,
                "duration_s": stamp_to_seconds(int(s.stamps_ns[-1] - s.stamps_ns[0])),
                "rmse": [float(x) for x in r.metrics.rmse],
                "mae": [float(x) for x in r.metrics.mae],
                "rmse_norm": float(r.metrics.rmse_norm), "mae_max": float(r.metrics.mae_max),
                "chattering": None if r.chattering is None else [float(x) for x in r.chattering],
                "torque_source": s.torque_source or None,
                "reduction": None if red is None else {
                    "rmse": [float(x) for x in red["rmse"]],
                    "mae": [float(x) for x in red["mae"]],
                    "rmse_norm": red["rmse_norm"], "mae_max": red["mae_max"]},
            })
        out["scenarios"].append({"scenario": table.scenario,
                                 "baseline": table.baseline.label, "runs": runs})
    return out
