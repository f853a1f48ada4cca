"""The paper's pick-and-place trajectory (section 4) and its joint reference. No ROS.

Path
----
Waypoints (a) -> (b) -> (a) -> (c) -> (a) of ``config/scenarios.yaml`` (task frame of
``robot.yaml``), repeated ``cycles`` times. Each move from ``A`` to ``B`` is a
"semi-ellipsoid" transit arc (paper section 4, height ``h`` = 0.038 m)::

    P(theta) = A + (B - A) (1 - cos theta) / 2 + h e_z sin theta,   theta in [0, pi]

For ``A``, ``B`` at the same height this is the half-ellipse of semi-axes ``|B - A| / 2``
and ``h`` in the vertical plane through both points. When their heights differ ((a) ->
(c)) the height of the chord is blended linearly along the horizontal progress, so the arc
is the half-ellipse with the chord ``AB`` as a diameter and ``h`` above the chord at mid
course, still in the vertical plane through ``A`` and ``B``.

Time law
--------
``theta = pi s(tau)``, ``tau = (t - t_0) / T``, with a rest-to-rest law ``s`` on [0, 1]
(cycloidal by default: ``s = tau - sin(2 pi tau) / (2 pi)``; zero velocity and
acceleration at both ends, bounded jerk). The Cartesian acceleration of a move,
curvature terms included, is ``a(t) = a_1(tau) / T^2`` where ``a_1`` is the acceleration of
the same move done in 1 s; hence the duration that makes ``max |a|`` equal the scenario's
limit (10 or 15 m/s^2, paper section 4.1) is exactly ``T = sqrt(max |a_1| / a_max)``, with
``max |a_1|`` found by a dense grid and golden-section refinement (relative error ~1e-9).
Every move of a scenario therefore reaches the limit once; between moves the plate rests
for ``dwell`` seconds. See ``docs/trajectory.md``.

Evaluation
----------
All sampling goes through one scalar kernel in plain ``math`` (arrays are looped over it),
so a time ``t`` gives the same floats whether it is sampled alone at 1 kHz in the
trajectory node or inside an array by :func:`sample_reference` in a headless run.
"""

from __future__ import annotations

import math
import numbers
from bisect import bisect_right
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from delta_common.config import ConfigError
from delta_common.timebase import NS_PER_S, stamp_to_seconds
from delta_traj.kinematics import (
    DeltaGeometry,
    PointInverseKinematics,
    conditioning,
    inverse,
    inverse_with_derivatives,
)

FloatArray = NDArray[np.float64]
Vec3 = tuple[float, float, float]

_ZERO: Vec3 = (0.0, 0.0, 0.0)
_TWO_PI = 2.0 * math.pi

#: Keys of the ``path`` section that a scenario may override.
PATH_KEYS = (
    "waypoints", "sequence", "transit_height", "dwell", "initial_rest", "final_rest",
    "cycles", "time_law",
)


class TrajectoryError(ValueError):
    """A trajectory cannot be built or sampled as asked."""


class TrajectoryConfigError(TrajectoryError, ConfigError):
    """The path or scenario configuration holds a missing or bad value."""


class UnknownScenarioError(TrajectoryConfigError):
    """The scenario name is not in ``scenarios.yaml``."""


# --------------------------------------------------------------------------- time laws
# Each law maps tau in [0, 1] to (s, ds/dtau, d2s/dtau2) with s(0) = 0, s(1) = 1 and
# zero first and second derivatives at both ends. ``xp`` is ``math`` (scalar kernel) or
# ``numpy`` (peak search on a grid).


def _cycloidal(tau: Any, xp: Any) -> tuple[Any, Any, Any]:
    arg = _TWO_PI * tau
    sin_arg = xp.sin(arg)
    return tau - sin_arg / _TWO_PI, 1.0 - xp.cos(arg), _TWO_PI * sin_arg


def _quintic(tau: Any, xp: Any) -> tuple[Any, Any, Any]:
    u = 1.0 - tau
    return (tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau), 30.0 * tau * tau * u * u,
            60.0 * tau * u * (1.0 - 2.0 * tau))


def _septic(tau: Any, xp: Any) -> tuple[Any, Any, Any]:
    u = 1.0 - tau
    return (tau**4 * (35.0 - 84.0 * tau + 70.0 * tau * tau - 20.0 * tau**3),
            140.0 * tau**3 * u**3, 420.0 * tau * tau * u * u * (1.0 - 2.0 * tau))


#: Rest-to-rest laws: cycloidal (continuous acceleration, jerk jumps to a bounded value at
#: the ends), quintic (same continuity, lower peak acceleration, higher end jerk), septic
#: (continuous jerk as well, zero jerk at the ends).
TIME_LAWS: dict[str, Callable[[Any, Any], tuple[Any, Any, Any]]] = {
    "cycloidal": _cycloidal,
    "quintic": _quintic,
    "septic": _septic,
}


# --------------------------------------------------------------------------- one move


@dataclass(frozen=True)
class TransitMove:
    """One semi-ellipsoid move from ``start`` to ``end`` (task frame, m) starting at ``t_start``."""

    start: Vec3
    end: Vec3
    height: float
    t_start: float
    duration: float
    peak_acceleration: float  # m/s^2 reached by this move (= the scenario's limit)

    @property
    def t_end(self) -> float:
        return self.t_start + self.duration


def _unit_acceleration_norm(start: FloatArray, end: FloatArray, height: float,
                            law: Callable[[Any, Any], tuple[Any, Any, Any]],
                            tau: FloatArray) -> FloatArray:
    """``|a_1(tau)|``: acceleration norm of the move done in 1 s (curvature terms included)."""
    s, s1, s2 = law(tau, np)
    theta = math.pi * s
    w = math.pi * s1
    alpha = math.pi * s2
    c, sn = np.cos(theta), np.sin(theta)
    chord = 0.5 * (c * w * w + sn * alpha)
    acc = chord[:, None] * (end - start)
    acc[:, 2] += height * (c * alpha - sn * w * w)
    return np.linalg.norm(acc, axis=1)


def _unit_peak(start: FloatArray, end: FloatArray, height: float,
               law: Callable[[Any, Any], tuple[Any, Any, Any]], grid: int = 4097) -> float:
    """``max_tau |a_1(tau)|`` by a grid and golden-section refinement of its top maxima."""

    def f(x: float) -> float:
        return float(_unit_acceleration_norm(start, end, height, law, np.array([x]))[0])

    tau = np.linspace(0.0, 1.0, grid)
    values = _unit_acceleration_norm(start, end, height, law, tau)
    best = float(values.max())
    if best == 0.0:
        return 0.0
    inner = np.flatnonzero((values[1:-1] >= values[:-2]) & (values[1:-1] >= values[2:])) + 1
    candidates = [i for i in inner if values[i] >= 0.99 * best] or [int(values.argmax())]
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    for i in candidates:
        lo, hi = tau[max(i - 1, 0)], tau[min(i + 1, grid - 1)]
        x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
        f1, f2 = f(x1), f(x2)
        for _ in range(60):
            if f1 >= f2:
                hi, x2, f2 = x2, x1, f1
                x1 = hi - ratio * (hi - lo)
                f1 = f(x1)
            else:
                lo, x1, f1 = x1, x2, f2
                x2 = lo + ratio * (hi - lo)
                f2 = f(x2)
        best = max(best, f1, f2)
    return best


# --------------------------------------------------------------------------- trajectory


def _vec3(value: Any, what: str) -> Vec3:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise TrajectoryConfigError(f"{what} must be 3 numbers, got {value!r}") from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise TrajectoryConfigError(f"{what} must be 3 finite numbers, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _number(value: Any, what: str, *, minimum: float = 0.0, strict: bool = False,
            error: type[TrajectoryError] = TrajectoryConfigError) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise error(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(x) or x < minimum or (strict and x == minimum):
        bound = ">" if strict else ">="
        raise error(f"{what} must be finite and {bound} {minimum:g}, got {x}")
    return x


def scenario_names(scenarios_cfg: dict[str, Any]) -> list[str]:
    """Names of the scenarios of ``scenarios.yaml`` (``["scenario1", "scenario2"]``)."""
    scenarios = scenarios_cfg.get("scenarios")
    if not isinstance(scenarios, dict) or not scenarios:
        raise TrajectoryConfigError("scenarios config: no 'scenarios' mapping")
    return list(scenarios)


def _waypoint_table(path: dict[str, Any]) -> dict[str, Vec3]:
    """Named waypoints: the ``waypoints`` mapping and every ``point_<name>`` key."""
    table: dict[str, Vec3] = {}
    for key, value in path.items():
        if key.startswith("point_"):
            table[key[len("point_"):]] = _vec3(value, f"path.{key}")
    extra = path.get("waypoints") or {}
    if not isinstance(extra, dict):
        raise TrajectoryConfigError("path.waypoints must map names to [x, y, z]")
    for name, value in extra.items():
        table[str(name)] = _vec3(value, f"path.waypoints.{name}")
    return table


class PickAndPlaceTrajectory:
    """Rest-to-rest semi-ellipsoid moves through waypoints, each at the peak acceleration.

    Timeline: ``initial_rest`` at the first waypoint, then the moves separated by
    ``dwell`` seconds of rest, then ``final_rest``. Outside ``[0, duration]`` the plate
    holds at the first / last waypoint.
    """

    def __init__(self, waypoints: Sequence[ArrayLike], peak_acceleration: float, *,
                 transit_height: float = 0.038, dwell: float = 0.0,
                 initial_rest: float = 0.0, final_rest: float = 0.0, cycles: int = 1,
                 time_law: str = "cycloidal", name: str = "") -> None:
        points = [_vec3(p, f"waypoint {i}") for i, p in enumerate(waypoints)]
        if len(points) < 2:
            raise TrajectoryConfigError("a trajectory needs at least two waypoints")
        self.peak_acceleration_limit = _number(peak_acceleration, "peak_acceleration",
                                               strict=True)
        self.transit_height = _number(transit_height, "transit_height")
        self.dwell = _number(dwell, "dwell")
        self.initial_rest = _number(initial_rest, "initial_rest")
        self.final_rest = _number(final_rest, "final_rest")
        if isinstance(cycles, bool) or not isinstance(cycles, numbers.Real) or not (
                float(cycles).is_integer() and cycles >= 1):
            raise TrajectoryConfigError(f"cycles must be an integer >= 1, got {cycles!r}")
        self.cycles = int(cycles)
        if time_law not in TIME_LAWS:
            raise TrajectoryConfigError(
                f"unknown time_law '{time_law}' (known: {', '.join(TIME_LAWS)})")
        self.time_law = time_law
        self.name = name
        if self.cycles > 1 and points[0] != points[-1]:
            raise TrajectoryConfigError(
                "cycles > 1 needs a sequence that ends where it starts")
        self._law = TIME_LAWS[time_law]
        self.waypoints: tuple[Vec3, ...] = tuple(points[:1] + points[1:] * self.cycles)

        # Per-move durations from the exact 1/T^2 scaling of the acceleration.
        law = self._law
        unit_peaks: dict[tuple[Vec3, Vec3], float] = {}
        moves: list[TransitMove] = []
        t = self.initial_rest
        for k in range(len(self.waypoints) - 1):
            a, b = self.waypoints[k], self.waypoints[k + 1]
            if (a, b) not in unit_peaks:
                unit_peaks[(a, b)] = _unit_peak(np.array(a), np.array(b),
                                                self.transit_height, law)
            peak1 = unit_peaks[(a, b)]
            if peak1 == 0.0:
                raise TrajectoryConfigError(
                    f"move {k + 1} from {a} to {b} has no motion (same point, zero height)")
            duration = math.sqrt(peak1 / self.peak_acceleration_limit)
            if k > 0:
                t += self.dwell
            moves.append(TransitMove(a, b, self.transit_height, t, duration,
                                     peak1 / duration**2))
            t += duration
        self.moves: tuple[TransitMove, ...] = tuple(moves)
        self.duration: float = t + self.final_rest

        # Flat tuples for the scalar kernel.
        self._starts = [m.t_start for m in moves]
        self._kernel = tuple(
            (m.t_start, m.duration, m.start, tuple(e - s for e, s in zip(m.end, m.start,
                                                                        strict=True)),
             m.height, m.end)
            for m in moves
        )

    # ----------------------------------------------------------------- construction

    @classmethod
    def from_config(cls, scenarios_cfg: dict[str, Any], scenario: str) -> PickAndPlaceTrajectory:
        """Build scenario ``scenario`` ("scenario1" | "scenario2") of ``scenarios.yaml``.

        The scenario's own keys override the ``path`` section's (any of :data:`PATH_KEYS`).
        Raises :class:`UnknownScenarioError` for an unknown name and
        :class:`TrajectoryConfigError` for a missing or bad value.
        """
        names = scenario_names(scenarios_cfg)
        if scenario not in names:
            raise UnknownScenarioError(
                f"unknown scenario '{scenario}' (known: {', '.join(names)})")
        path = scenarios_cfg.get("path")
        if not isinstance(path, dict):
            raise TrajectoryConfigError("scenarios config: no 'path' mapping")
        spec = scenarios_cfg["scenarios"][scenario] or {}
        if not isinstance(spec, dict):
            raise TrajectoryConfigError(f"scenario '{scenario}' must be a mapping")
        merged = {**path, **{k: v for k, v in spec.items() if k in PATH_KEYS
                             or k.startswith("point_")}}
        table = _waypoint_table(merged)
        sequence = merged.get("sequence")
        if not isinstance(sequence, list) or len(sequence) < 2:
            raise TrajectoryConfigError("path.sequence must list at least two waypoint names")
        unknown = [str(n) for n in sequence if str(n) not in table]
        if unknown:
            raise TrajectoryConfigError(
                f"path.sequence names unknown waypoints {unknown} (known: {sorted(table)})")
        if "peak_acceleration" not in spec:
            raise TrajectoryConfigError(f"scenario '{scenario}' has no peak_acceleration")
        return cls(
            [table[str(n)] for n in sequence],
            spec["peak_acceleration"],
            transit_height=merged.get("transit_height", 0.038),
            dwell=merged.get("dwell", 0.0),
            initial_rest=merged.get("initial_rest", 0.0),
            final_rest=merged.get("final_rest", 0.0),
            cycles=merged.get("cycles", 1),
            time_law=str(merged.get("time_law", "cycloidal")),
            name=scenario,
        )

    # ----------------------------------------------------------------- evaluation

    @property
    def start_point(self) -> Vec3:
        return self.waypoints[0]

    @property
    def end_point(self) -> Vec3:
        return self.waypoints[-1]

    @property
    def peak_acceleration(self) -> float:
        """The largest Cartesian acceleration norm of the trajectory (m/s^2)."""
        return max(m.peak_acceleration for m in self.moves)

    def state_tuple(self, t: float) -> tuple[Vec3, Vec3, Vec3]:
        """``(p, v, a)`` at time ``t`` (s) as 3-tuples of floats: the scalar kernel."""
        if not math.isfinite(t):
            raise TrajectoryError(f"time must be finite, got {t}")
        i = bisect_right(self._starts, t) - 1
        if i < 0:
            return self.waypoints[0], _ZERO, _ZERO
        t0, duration, start, chord, height, end = self._kernel[i]
        tau = (t - t0) / duration
        if tau >= 1.0:
            return end, _ZERO, _ZERO
        s, s1, s2 = self._law(tau, math)
        theta = math.pi * s
        w = math.pi * s1 / duration  # d theta / dt
        alpha = math.pi * s2 / (duration * duration)  # d2 theta / dt2
        c = math.cos(theta)
        sn = math.sin(theta)
        k0 = 0.5 * (1.0 - c)
        k1 = 0.5 * sn * w
        k2 = 0.5 * (c * w * w + sn * alpha)
        dx, dy, dz = chord
        p = (start[0] + dx * k0, start[1] + dy * k0, start[2] + dz * k0 + height * sn)
        v = (dx * k1, dy * k1, dz * k1 + height * c * w)
        a = (dx * k2, dy * k2, dz * k2 + height * (c * alpha - sn * w * w))
        return p, v, a

    def cartesian(self, t: float | ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Plate position (m), velocity (m/s), acceleration (m/s^2), task frame.

        ``t`` a float gives arrays of shape (3,); an array of shape ``S`` gives ``S + (3,)``.
        """
        if _is_scalar(t):
            p, v, a = self.state_tuple(float(t))  # type: ignore[arg-type]
            return np.array(p), np.array(v), np.array(a)
        times = _times(t)
        out = np.empty((3, times.size, 3))
        for n, tn in enumerate(times.ravel().tolist()):
            out[0, n], out[1, n], out[2, n] = self.state_tuple(tn)
        shape = (*times.shape, 3)
        return out[0].reshape(shape), out[1].reshape(shape), out[2].reshape(shape)

    def __repr__(self) -> str:
        return (f"PickAndPlaceTrajectory({self.name or 'custom'}: {len(self.moves)} moves, "
                f"{self.duration:.4f} s, peak {self.peak_acceleration:.4g} m/s^2)")


def _is_scalar(t: Any) -> bool:
    return isinstance(t, (float, int)) and not isinstance(t, bool)


def _times(t: ArrayLike) -> FloatArray:
    try:
        times = np.asarray(t, dtype=float)
    except (TypeError, ValueError):
        raise TrajectoryError("times must be numbers") from None
    if not np.all(np.isfinite(times)):
        raise TrajectoryError("times must be finite")
    return times


# --------------------------------------------------------------------------- joints


@dataclass(frozen=True)
class PathConditioning:
    """Worst values along a trajectory (see :func:`delta_traj.kinematics.conditioning`)."""

    min_serial: float
    min_parallel: float
    q_min: FloatArray  # per joint, rad
    q_max: FloatArray
    max_qd: FloatArray  # per joint, |rad/s|
    max_qdd: FloatArray  # per joint, |rad/s^2|


def path_conditioning(geometry: DeltaGeometry, trajectory: PickAndPlaceTrajectory,
                      step: float = 1e-3) -> PathConditioning:
    """Sample ``trajectory`` every ``step`` s (plus every move's end) and report its worst
    singularity measures and joint ranges. Raises the kinematics errors if any sample is
    unreachable or singular."""
    step = _number(step, "step", strict=True, error=TrajectoryError)
    times = np.unique(np.concatenate([
        np.arange(0.0, trajectory.duration, step), [trajectory.duration],
        [m.t_end for m in trajectory.moves],
    ]))
    p, v, a = trajectory.cartesian(times)
    q, qd, qdd = inverse_with_derivatives(geometry, p, v, a)
    serial, parallel = conditioning(geometry, q)
    return PathConditioning(float(serial.min()), float(parallel.min()), q.min(axis=0),
                            q.max(axis=0), np.abs(qd).max(axis=0), np.abs(qdd).max(axis=0))


class JointReference:
    """Joint reference ``q_d, qd_d, qdd_d`` of a Cartesian trajectory.

    ``qd = J^-1 v`` and ``qdd = J^-1 (a - J_dot qd)``, solved arm by arm in closed form
    (:class:`delta_traj.kinematics.PointInverseKinematics`). Construction checks the whole
    path (every ``check_step`` s) for reachability and singularities, so a bad geometry
    fails here and not in the middle of a run; ``conditioning`` holds the worst values.
    """

    def __init__(self, geometry: DeltaGeometry, trajectory: PickAndPlaceTrajectory, *,
                 check_step: float | None = 1e-3) -> None:
        self.geometry = geometry
        self.trajectory = trajectory
        self._ik = PointInverseKinematics(geometry)
        self.conditioning: PathConditioning | None = (
            path_conditioning(geometry, trajectory, check_step) if check_step else None)

    def sample_tuple(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...],
                                              tuple[float, ...]]:
        """``(q, qd, qdd)`` at time ``t`` as 3-tuples of floats (rad, rad/s, rad/s^2)."""
        return self._ik.solve(*self.trajectory.state_tuple(t))

    def sample(self, t: float | ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(q, qd, qdd)`` at ``t`` (s): shape (3,) for a float, ``S + (3,)`` for an array."""
        if _is_scalar(t):
            q, qd, qdd = self._ik.solve(*self.trajectory.state_tuple(float(t)))  # type: ignore[arg-type]
            return np.array(q), np.array(qd), np.array(qdd)
        times = _times(t)
        out = np.empty((3, times.size, 3))
        for n, tn in enumerate(times.ravel().tolist()):
            out[0, n], out[1, n], out[2, n] = self._ik.solve(*self.trajectory.state_tuple(tn))
        shape = (*times.shape, 3)
        return out[0].reshape(shape), out[1].reshape(shape), out[2].reshape(shape)


def sample_reference(geometry: DeltaGeometry, trajectory: PickAndPlaceTrajectory,
                     period: float, *, t_end: float | None = None) -> dict[str, FloatArray]:
    """Sample the trajectory every ``period`` s from 0 to ``t_end`` (default: its duration).

    Times follow :mod:`delta_common.timebase`: ``t_k = k * period_ns / 1e9`` with
    ``period_ns = round(period * 1e9)``; the last sample is the first at or after
    ``t_end``. Returns ``t`` (n,), and ``p``, ``v``, ``a`` (task frame), ``q``, ``qd``,
    ``qdd`` (n, 3), bit-identical to :meth:`JointReference.sample` at the same times.
    """
    period = _number(period, "period", strict=True, error=TrajectoryError)
    period_ns = round(period * NS_PER_S)
    if period_ns < 1:
        raise TrajectoryError(f"period must be at least 1 ns, got {period} s")
    end = (trajectory.duration if t_end is None
           else _number(t_end, "t_end", error=TrajectoryError))
    end_ns = math.ceil(end * NS_PER_S - 1e-3)  # tolerate the rounding of end itself
    count = -(-end_ns // period_ns) + 1
    t = np.array([stamp_to_seconds(k * period_ns) for k in range(count)])
    ik = PointInverseKinematics(geometry)
    out = np.empty((6, count, 3))
    for n, tn in enumerate(t.tolist()):
        p, v, a = trajectory.state_tuple(tn)
        out[0, n], out[1, n], out[2, n] = p, v, a
        out[3, n], out[4, n], out[5, n] = ik.solve(p, v, a)
    return {"t": t, "p": out[0], "v": out[1], "a": out[2], "q": out[3], "qd": out[4],
            "qdd": out[5]}


def report(robot_path: str | None = None, scenarios_path: str | None = None) -> str:
    """Figures of every scenario: durations, peak acceleration (sampled every 10 us),
    singularity margins along the path, and the cost of one scalar ``JointReference.sample``.
    Run ``python -m delta_traj.trajectory``; timings are machine- and load-dependent."""
    import timeit

    from delta_common.config import load_scenarios
    from delta_common.robot_config import load_robot_config

    geometry = DeltaGeometry.from_config(load_robot_config(robot_path))
    cfg = load_scenarios(scenarios_path)
    lines = []
    for name in scenario_names(cfg):
        traj = PickAndPlaceTrajectory.from_config(cfg, name)
        ref = JointReference(geometry, traj, check_step=2e-4)
        t = np.arange(0.0, traj.duration, 1e-5)
        peak = float(np.linalg.norm(traj.cartesian(t)[2], axis=-1).max())
        worst = ref.conditioning
        assert worst is not None
        timer = timeit.Timer("ref.sample(t)", globals={
            "ref": ref, "t": traj.moves[0].t_start + 0.37 * traj.moves[0].duration})
        per_call = min(timer.repeat(repeat=5, number=2000)) / 2000 * 1e6
        lines += [
            f"{name}: limit {traj.peak_acceleration_limit:g} m/s^2, sampled peak {peak:.6f} "
            f"m/s^2, duration {traj.duration:.4f} s "
            f"(moves {', '.join(f'{m.duration:.4f}' for m in traj.moves)} s)",
            f"  min serial measure {worst.min_serial:.4f}, min parallel measure "
            f"{worst.min_parallel:.4f}, q in [{worst.q_min.min():.4f}, {worst.q_max.max():.4f}]"
            f" rad, max |qd| {worst.max_qd.max():.3f} rad/s, max |qdd| "
            f"{worst.max_qdd.max():.2f} rad/s^2",
            f"  JointReference.sample(t) scalar: {per_call:.2f} us per call (best of 5)",
        ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(report())


def path_start_joints(geometry: DeltaGeometry, scenarios_cfg: dict[str, Any]) -> FloatArray:
    """Joint angles at the path's first waypoint: where every run (headless or graph) starts.

    Every scenario of ``scenarios.yaml`` starts there, so the simulator can place the robot
    without knowing which scenario the trajectory node will play.
    """
    path = scenarios_cfg.get("path")
    if not isinstance(path, dict) or not path.get("sequence"):
        raise TrajectoryConfigError("scenarios config: path.sequence is missing")
    table = _waypoint_table(path)
    first = str(path["sequence"][0])
    if first not in table:
        raise TrajectoryConfigError(f"path.sequence starts at unknown waypoint '{first}'")
    return inverse(geometry, np.asarray(table[first], dtype=float))
