"""Bring-up of new drives: direction, counts per radian and the homing offset (ROS-free).

``delta_can_bridge --ros-args -p bringup:=true`` runs :func:`run_bringup` instead of
tracking. One drive at a time is enabled (the others stay SWITCH ON DISABLED) and moved at
low torque (``bringup_torque``, joint side) by a velocity loop in encoder counts, which
needs neither the direction nor the offset yet. It relies on the two mechanical stops of
each arm lying at robot.yaml's ``joint_limits`` (``lower``: arm raised, ``upper``: arm swung
inwards past the vertical) and on gravity to tell them apart:

1. **polarity**: a short pulse of positive torque (per mille) must move the counts up (or
   press the arm into a stop, then a negative pulse must move them down): a drive whose
   torque and position disagree in sign (its polarity 0x607E) is reported and skipped,
   since no loop can run on it;
2. **stops**: at ``bringup_speed`` towards increasing counts until the arm stalls (counts
   ``c_a``), released for 0.1 s (it falls away from the stop by ``d_a``), then the same
   towards decreasing counts (``c_b``, ``d_b``);
3. **which is which**: gravity pulls harder at the raised stop (``lower``, ``G cos q``)
   than at the inner one, so the stop the arm falls away from faster is ``lower``. Then
   ``direction = sign(c_upper - c_lower)``, ``counts per radian = |c_upper - c_lower| /
   (upper - lower)`` against the expected ``counts_per_rev * ratio / 2 pi``, and the
   ``position_offset`` that makes the stops read ``lower`` and ``upper``.

docs/can_bridge.md has the whole procedure (and what to do when the stops are elsewhere).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from delta_can.bridge import BridgeState, DriveBridge

#: An arm "moves" when it turns more than this (rad).
MOVE_THRESHOLD_RAD = 0.02
#: Stalled: slower than this fraction of the bring-up speed ...
STALL_SPEED_FRACTION = 0.1
#: ... for this long (s).
STALL_TIME_S = 0.15
#: Probe pulse length (s).
PROBE_TIME_S = 0.15
#: Release at a stop this long to see how hard gravity pulls there (s).
RELEASE_TIME_S = 0.1


class BringupError(RuntimeError):
    """The bring-up could not run (a drive did not enable, the bridge tripped)."""


@dataclass(frozen=True)
class JointBringup:
    """What the bring-up found for one joint."""

    joint: int  # 1..3
    node_id: int
    direction: float | None  # the `direction` parameter to use (+1 / -1)
    polarity_ok: bool | None  # the drive's torque and position agree in sign
    counts_per_rad: float | None  # measured between the stops
    expected_counts_per_rad: float
    position_offset: float | None  # the `position_offset` to use, rad
    counts_upper: int | None  # counts on the stop at joint_limits.upper (arm swung in)
    counts_lower: int | None  # counts on the stop at joint_limits.lower (arm raised)
    notes: tuple[str, ...] = field(default_factory=tuple)

    def lines(self) -> list[str]:
        """The report as text lines."""
        def fmt(value: float | None, spec: str) -> str:
            return "not measured" if value is None else format(value, spec)

        ratio = (f" ({self.counts_per_rad / self.expected_counts_per_rad:.3f} of expected)"
                 if self.counts_per_rad else "")
        out = [f"joint {self.joint} (node {self.node_id}): direction "
               f"{fmt(self.direction, '+.0f')}, torque/position polarity "
               f"{'ok' if self.polarity_ok else 'WRONG (drive 0x607E)' if self.polarity_ok is not None else 'not measured'}",  # noqa: E501
               f"  counts per radian {fmt(self.counts_per_rad, '.1f')} (expected "
               f"{self.expected_counts_per_rad:.1f}){ratio}",
               f"  position_offset {fmt(self.position_offset, '.5f')} rad (stops at "
               f"{self.counts_lower} counts = joint_limits.lower, {self.counts_upper} = "
               "joint_limits.upper)"]
        out += [f"  note: {n}" for n in self.notes]
        return out


def summary(results: list[JointBringup]) -> list[str]:
    """The parameters to put into the bridge's params file, as YAML lines."""
    direction = [r.direction if r.direction is not None else float("nan") for r in results]
    offset = [r.position_offset if r.position_offset is not None else float("nan")
              for r in results]
    return [f"direction: [{', '.join(f'{d:.1f}' for d in direction)}]",
            f"position_offset: [{', '.join(f'{o:.5f}' for o in offset)}]"]


class _Mover:
    """Runs the cycles of one joint's bring-up (manual torque, velocity loop, stall)."""

    def __init__(self, bridge: DriveBridge, joint: int, advance: Callable[[], None],
                 torque: float, speed: float, timeout_s: float) -> None:
        self.bridge = bridge
        self.joint = joint
        self.advance = advance
        self.torque = float(torque)
        units = bridge.units
        self.counts_per_rad = units.counts_per_rev * units.gear_ratio / (2 * math.pi)
        self.speed_counts = speed * self.counts_per_rad  # counts/s
        self.period = bridge.config.sync_period
        self.timeout_cycles = round(timeout_s / self.period)
        # joint torque that gives positive per mille (the bridge multiplies by direction)
        self.up = float(units.direction[joint])

    def sample(self) -> tuple[int, float]:
        link = self.bridge.links[self.joint]
        counts_per_s = link.velocity_units / self.bridge.units.velocity_units_per_count_s
        return int(link.position_counts), float(counts_per_s)

    def apply(self, permille_sign_torque: float) -> None:
        """One cycle at ``permille_sign_torque`` N*m, signed like the drive's per mille."""
        tau_vec = np.zeros(3)
        tau_vec[self.joint] = self.up * permille_sign_torque
        self.bridge.set_manual_torque(tau_vec)
        self.advance()
        if self.bridge.state is not BridgeState.RUNNING:
            trip = self.bridge.trip
            raise BringupError(f"bridge {self.bridge.state.value}"
                               + (f" ({trip.kind}: {trip.message})" if trip else ""))

    def hold(self, tau: float, seconds: float) -> int:
        """Apply ``tau`` for ``seconds``; the counts moved."""
        start = self.sample()[0]
        for _ in range(max(1, round(seconds / self.period))):
            self.apply(tau)
        return self.sample()[0] - start

    def move(self, sign: float) -> tuple[int, bool]:
        """Velocity loop towards increasing (``sign`` +1) or decreasing counts until the arm
        stalls on a stop; (counts there, stalled before the timeout). PI on the speed, its
        output limited to ``torque``."""
        target = sign * self.speed_counts
        kp = self.torque / self.speed_counts  # full torque at a speed error of `speed`
        ki = kp / 0.05
        integral = 0.0
        slow = STALL_SPEED_FRACTION * self.speed_counts
        start = self.sample()[0]
        left = False  # a stall counts once the arm has left where it started
        still = 0
        bound = self.torque / ki
        for _ in range(self.timeout_cycles):
            c, v = self.sample()
            left = left or abs(c - start) > MOVE_THRESHOLD_RAD * self.counts_per_rad
            error = target - v
            integral = float(np.clip(integral + error * self.period, -bound, bound))
            u = float(np.clip(kp * error + ki * integral, -self.torque, self.torque))
            self.apply(u)
            still = still + 1 if left and abs(v) < slow else 0
            if still * self.period >= STALL_TIME_S:
                return self.sample()[0], True
        return self.sample()[0], False


def bringup_joint(bridge: DriveBridge, joint: int, advance: Callable[[], None], *,
                  torque: float, speed: float, timeout_s: float) -> JointBringup:
    """Enable one drive alone, find its direction, stops and offset (module docstring)."""
    mask = [j == joint for j in range(3)]
    bridge.set_manual_torque(np.zeros(3))
    bridge.set_enable_mask(mask)
    for _ in range(round(bridge.config.enable_timeout / bridge.config.sync_period) + 50):
        if bridge.state is BridgeState.RUNNING:
            break
        advance()
    if bridge.state is not BridgeState.RUNNING:
        raise BringupError(f"joint {joint + 1}: drive not enabled ({bridge.state.value})")
    mover = _Mover(bridge, joint, advance, torque, speed, timeout_s)
    units = bridge.units
    node_id = bridge.links[joint].node_id
    expected = mover.counts_per_rad
    threshold = MOVE_THRESHOLD_RAD * mover.counts_per_rad
    notes: list[str] = []

    def result(direction: float | None = None, polarity: bool | None = None,
               per_rad: float | None = None, offset: float | None = None,
               upper: int | None = None, lower: int | None = None) -> JointBringup:
        bridge.set_manual_torque(np.zeros(3))
        return JointBringup(joint + 1, node_id, direction, polarity, per_rad, expected,
                            offset, upper, lower, tuple(notes))

    mover.hold(0.0, 0.3)  # settle where gravity puts the arm
    polarity: bool | None = None
    for sign in (1.0, -1.0):
        moved = mover.hold(sign * torque, PROBE_TIME_S)
        mover.hold(0.0, 0.2)
        if abs(moved) > threshold:
            polarity = float(np.sign(moved)) == sign
            break
    if polarity is None:
        notes.append(f"neither +{torque:g} nor -{torque:g} N*m moved the arm (brake, "
                     "wiring, or bringup_torque too low?)")
        return result()
    if not polarity:
        notes.append("positive torque moves the counts down: the drive's torque and "
                     "position polarity disagree (0x607E); fix it before anything else")
        return result(polarity=False)
    stops = []
    for sign in (1.0, -1.0):
        counts, stalled = mover.move(sign)
        if not stalled:
            notes.append(f"no stop reached towards {'increasing' if sign > 0 else 'decreasing'}"
                         " counts within bringup_timeout")
            return result(polarity=True)
        fall = abs(mover.hold(0.0, RELEASE_TIME_S))
        stops.append((counts, fall))
    (c_a, fall_a), (c_b, fall_b) = stops
    if max(fall_a, fall_b) < threshold or \
            abs(fall_a - fall_b) < 0.2 * max(fall_a, fall_b):
        notes.append(f"gravity does not tell the stops apart (the arm fell {fall_a} and "
                     f"{fall_b} counts): set direction by eye")
        return result(polarity=True, per_rad=abs(c_a - c_b) / (bridge.joint_upper
                                                                  - bridge.joint_lower))
    c_lower, c_upper = (c_a, c_b) if fall_a > fall_b else (c_b, c_a)
    direction = float(np.sign(c_upper - c_lower))
    span = float(bridge.joint_upper - bridge.joint_lower)
    per_rad = abs(c_upper - c_lower) / span
    rpc = units.rad_per_count
    offset = 0.5 * ((bridge.joint_upper - direction * c_upper * rpc)
                    + (bridge.joint_lower - direction * c_lower * rpc))
    mover.hold(0.0, 0.2)
    return result(direction, True, per_rad, offset, c_upper, c_lower)


def run_bringup(bridge: DriveBridge, advance: Callable[[], None], *, torque: float,
                speed: float, timeout_s: float) -> list[JointBringup]:
    """The bring-up of the three joints in turn; every drive disabled at the end.

    ``advance()`` returns once one more cycle has run and its sample arrived (stepped:
    ``CanLoop.step``; realtime: wait for the next feedback).
    """
    results = []
    try:
        for joint in range(3):
            results.append(bringup_joint(bridge, joint, advance, torque=torque, speed=speed,
                                         timeout_s=timeout_s))
    finally:
        bridge.set_manual_torque(np.zeros(3))
        bridge.set_enable_mask([False, False, False])
        for _ in range(5):
            with_state = bridge.state
            if with_state is BridgeState.TRIPPED:
                break
            advance()
    return results
