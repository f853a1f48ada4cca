"""Bring-up of new drives: direction, counts per radian and the homing offset (ROS-free).

``delta_can_bridge --ros-args -p bringup:=true`` runs :func:`run_bringup` instead of
tracking. One drive at a time is enabled (the others stay SWITCH ON DISABLED), with the
arm resting on its lower (hanging) stop, and moved at low torque (``bringup_torque``,
joint side) with a velocity loop of its own, which needs neither the direction nor the
offset yet:

1. **probe**: +torque for a moment, then -torque; the sign that moves the arm lifts it
   (the other presses it into the stop). The counts' sign while lifting gives the
   direction, ``direction = -sign(d counts)`` (lifting decreases the joint angle, which
   is measured below the horizontal); a drive whose position and torque disagree in sign
   (its polarity 0x607E) is reported;
2. **lift** at ``bringup_speed`` until the arm stalls on its upper stop (counts ``c_up``);
3. **lower** at the same speed until it rests on the hanging stop again (``c_home``).

With the stops at robot.yaml's ``joint_limits`` (``upper`` = hanging, ``lower`` = lifted),
the report gives ``counts per radian = |c_home - c_up| / (upper - lower)`` against the
expected ``counts_per_rev * ratio / 2 pi``, and the ``position_offset`` that makes the
hanging stop read ``joint_limits.upper``. docs/can_bridge.md has the whole procedure.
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
PROBE_TIME_S = 0.25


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
    counts_home: int | None  # counts on the hanging stop
    counts_up: int | None  # counts on the upper stop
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
               f"  position_offset {fmt(self.position_offset, '.5f')} rad (hanging stop at "
               f"{self.counts_home} counts, upper stop at {self.counts_up})"]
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
        self.counts_per_rad = bridge.units.counts_per_rev * bridge.units.gear_ratio / (
            2 * math.pi)
        self.speed_counts = speed * self.counts_per_rad  # counts/s
        self.period = bridge.config.sync_period
        self.timeout_cycles = round(timeout_s / self.period)

    def sample(self) -> tuple[int, float]:
        link = self.bridge.links[self.joint]
        counts_per_s = link.velocity_units / self.bridge.units.velocity_units_per_count_s
        return int(link.position_counts), float(counts_per_s)

    def apply(self, tau: float) -> None:
        tau_vec = np.zeros(3)
        tau_vec[self.joint] = tau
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

    def move(self, lift_sign: float, counts_sign: float, up: bool) -> tuple[int, bool]:
        """Velocity loop towards a stop; (counts at the stall, stalled before timeout).

        ``lift_sign``: joint torque sign that lifts; ``counts_sign``: sign of the counts
        while lifting. The loop is PI on the speed along the lift direction, its output
        limited to ``torque`` (lifting) or the gravity share it needs (lowering).
        """
        target = self.speed_counts if up else -self.speed_counts
        kp = self.torque / self.speed_counts  # full torque at a speed error of `speed`
        ki = kp / 0.05
        integral = self.torque * 0.5 / ki if not up else 0.0  # lowering starts supporting
        slow = STALL_SPEED_FRACTION * self.speed_counts
        start = self.sample()[0]
        left = False  # a stall counts once the arm has left where it started
        still = 0
        for _ in range(self.timeout_cycles):
            c, v = self.sample()
            left = left or abs(c - start) > MOVE_THRESHOLD_RAD * self.counts_per_rad
            v_lift = counts_sign * v
            error = target - v_lift
            integral = float(np.clip(integral + error * self.period, -self.torque / ki,
                                     self.torque / ki))
            u = float(np.clip(kp * error + ki * integral, -self.torque, self.torque))
            self.apply(lift_sign * u)
            still = still + 1 if left and abs(v_lift) < slow else 0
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
    notes: list[str] = []
    rest = mover.hold(0.0, 0.3)
    if abs(rest) > MOVE_THRESHOLD_RAD * mover.counts_per_rad:
        notes.append(f"the arm moved {rest} counts at zero torque: it was not resting on "
                     "its hanging stop")
    threshold = MOVE_THRESHOLD_RAD * mover.counts_per_rad
    lift_sign = counts_sign = 0.0
    for sign in (1.0, -1.0):
        moved = mover.hold(sign * torque, PROBE_TIME_S)
        if abs(moved) > threshold:
            lift_sign, counts_sign = sign, float(np.sign(moved))
            break
    expected = mover.counts_per_rad
    if not lift_sign:
        notes.append(f"neither +{torque:g} nor -{torque:g} N*m moved the arm (brake, "
                     "wiring, bringup_torque below gravity?)")
        mover.apply(0.0)
        return JointBringup(joint + 1, node_id, None, None, None, expected, None, None, None,
                            tuple(notes))
    direction = -counts_sign  # lifting decreases the joint angle
    motor_sign = lift_sign * float(units.direction[joint])  # per mille sign that lifted
    polarity_ok = motor_sign == counts_sign
    c_up, up_ok = mover.move(lift_sign, counts_sign, up=True)
    if not up_ok:
        notes.append("the upper stop was not reached within bringup_timeout")
    c_home, home_ok = mover.move(lift_sign, counts_sign, up=False)
    if not home_ok:
        notes.append("the hanging stop was not reached within bringup_timeout")
    mover.hold(0.0, 0.2)
    span = float(bridge.joint_upper - bridge.joint_lower)
    counts_per_rad = abs(c_home - c_up) / span if up_ok and home_ok else None
    offset = (bridge.joint_upper - direction * c_home * units.rad_per_count) if home_ok \
        else None
    bridge.set_manual_torque(np.zeros(3))
    return JointBringup(joint + 1, node_id, direction, polarity_ok, counts_per_rad, expected,
                        offset, c_home if home_ok else None, c_up if up_ok else None,
                        tuple(notes))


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
