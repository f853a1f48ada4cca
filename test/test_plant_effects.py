"""Actuation effects of the plant (issue 15), each against an analytic expectation.

Every effect is a key of ``config/robot.yaml`` whose default is the ideal actuator; the
Tables 3/4 numbers with the defaults are checked elsewhere (test_experiment_headless).
The runs here are short and mostly use gravity 0 at the symmetric pose (plate on the
base axis), where the three arms move alike and an analytic answer exists.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from delta_common.config import load_scenarios
from delta_common.robot_config import RobotConfig, RobotConfigError, load_robot_config
from delta_sim.model import MassModel, joint_space_inertia
from delta_sim.plant import DeltaPlant, GearStiffnessError, MeasuredState, track_path
from delta_traj.kinematics import DeltaGeometry, inverse

BASE = load_robot_config()
GEO = DeltaGeometry.from_config(BASE)
Q_SYM = inverse(GEO, [0.0, 0.0, load_scenarios()["path"]["point_a"][2]])
ETA = BASE.gear.efficiency
#: No gravity, no dry friction: the arms stay exactly at rest under zero torque.
FREE = {"gravity": 0.0, "friction.coulomb": 0.0, "friction.viscous": 0.0}


def _run(cfg: RobotConfig, torques: np.ndarray, q0: np.ndarray = Q_SYM,
         **plant_args) -> list[MeasuredState]:
    with DeltaPlant(cfg, **plant_args) as plant:
        states = [plant.reset(q0)]
        states += [plant.step(tau) for tau in torques]
    return states


def _field(states: list[MeasuredState], name: str) -> np.ndarray:
    return np.array([getattr(s, name) for s in states])


# ------------------------------------------------------------------------ defaults / keys

def test_the_default_keys_are_the_ideal_actuator() -> None:
    assert BASE.actuation.command_delay_steps == 0 and BASE.encoder.delay_steps == 0
    assert BASE.motor.current_loop_bandwidth_hz is None and BASE.motor.torque_ripple == 0.0
    assert BASE.gear.stiffness is None and BASE.gear.backlash_deg == 0.0
    assert BASE.friction.static is None and BASE.simulation.substeps == 1
    states = _run(BASE, np.full((5, 3), -0.3))
    for s in states:
        np.testing.assert_array_equal(s.q_motor, s.q_true)   # rigid: motor side = arm


@pytest.mark.parametrize(("override", "key"), [
    ({"gear.backlash_deg": 0.5}, "gear.backlash_deg"),
    ({"gear.damping": 0.1}, "gear.damping"),
    ({"friction.static": 0.08}, "friction.stribeck_velocity"),
    ({"friction.static": 0.01, "friction.stribeck_velocity": 0.1}, "friction.static"),
    ({"motor.torque_ripple": 0.05}, "motor.ripple_periods_per_rev"),
    ({"simulation.substeps": 0}, "simulation.substeps"),
    ({"actuation.command_delay_steps": -1}, "actuation.command_delay_steps"),
    ({"motor.current_loop_bandwidth_hz": 0.0}, "motor.current_loop_bandwidth_hz"),
])
def test_inconsistent_effect_keys_are_named(override: dict, key: str) -> None:
    with pytest.raises(RobotConfigError) as info:
        BASE.with_overrides(override)
    assert info.value.key == key


def test_a_gear_too_stiff_for_the_step_asks_for_substeps() -> None:
    stiff = BASE.with_overrides({"gear.stiffness": 1.0e5})
    with DeltaPlant(stiff) as plant, pytest.raises(GearStiffnessError,
                                                   match=r"simulation\.substeps >= \d+"):
        plant.reset(Q_SYM)


# ------------------------------------------------------------------------ command delay

@pytest.mark.parametrize("delay", [1, 3])
def test_command_delay_starts_the_response_d_steps_later(delay: int) -> None:
    rng = np.random.default_rng(1)
    torques = rng.normal(0.0, 0.2, (40, 3))
    free = BASE.with_overrides(FREE)
    now = _run(free, torques)
    late = _run(free.with_overrides({"actuation.command_delay_steps": delay}), torques)
    for k in range(delay + 1):                     # nothing moves before step d
        np.testing.assert_array_equal(late[k].q_true, Q_SYM)
        np.testing.assert_array_equal(late[k].tau_applied, np.zeros(3))
    for k in range(len(now) - delay):              # then the same response, d steps later
        np.testing.assert_allclose(late[k + delay].q_true, now[k].q_true, rtol=0, atol=1e-12)
        np.testing.assert_allclose(late[k + delay].tau_applied, now[k].tau_applied,
                                   rtol=0, atol=1e-12)


def test_clearing_the_delay_line_stops_the_queued_commands() -> None:
    cfg = BASE.with_overrides({**FREE, "actuation.command_delay_steps": 2})
    with DeltaPlant(cfg) as plant:
        plant.reset(Q_SYM)
        plant.step([0.3, 0.3, 0.3])
        plant.step([0.3, 0.3, 0.3])
        plant.clear_pending_commands()
        assert np.all(plant.step([0.3, 0.3, 0.3]).tau_applied == 0.0)


# ------------------------------------------------------------------------ current loop

@pytest.mark.parametrize("substeps", [1, 4])
def test_current_loop_step_response_has_the_configured_time_constant(substeps: int) -> None:
    bandwidth = 150.0                                      # Hz: tau_e = 1.06 ms
    cfg = BASE.with_overrides({"gravity": 0.0, "motor.current_loop_bandwidth_hz": bandwidth,
                               "simulation.substeps": substeps})
    command = 0.2
    states = _run(cfg, np.full((12, 3), command))
    applied = _field(states, "tau_applied")[1:, 0]          # mean over steps 0, 1, ...
    final = ETA * command
    gap = 1.0 - applied / final                             # exactly c * exp(-k h / tau_e)
    h = BASE.sampling_period
    tau_fit = -h / np.mean(np.diff(np.log(gap)))
    tau_e = 1.0 / (2.0 * math.pi * bandwidth)
    assert tau_fit == pytest.approx(tau_e, rel=0.01)
    # The mean of (1 - e^{-t/tau}) over the first step, as the drive's averaged current.
    assert applied[0] == pytest.approx(final * (1.0 - tau_e / h * (1.0 - math.exp(-h / tau_e))),
                                       rel=1e-6)
    ideal = _run(BASE.with_overrides({"gravity": 0.0}), np.full((2, 3), command))
    assert ideal[1].tau_applied[0] == pytest.approx(final, rel=1e-12)   # no lag by default


# ------------------------------------------------------------------------ compliance

def test_locked_motor_resonance_is_sqrt_k_over_j_arm() -> None:
    k = 2000.0
    # A huge rotor inertia locks the motor side; gravity and friction off.
    cfg = BASE.with_overrides({**FREE, "motor.rotor_inertia": 10.0, "gear.stiffness": k})
    arm = dataclasses.replace(MassModel.from_config(cfg), reflected_inertia=0.0)
    v = np.ones(3) / math.sqrt(3.0)                       # the symmetric mode at Q_SYM
    j_arm = float(v @ joint_space_inertia(GEO, arm, Q_SYM) @ v)
    expected = math.sqrt(k / j_arm) / (2.0 * math.pi)
    kick = {"force": {"kind": "step", "vector": [0.0, 0.0, -5.0], "start_time": 0.0,
                      "end_time": 0.005}}
    states = _run(cfg, np.zeros((600, 3)), disturbances=kick)
    x = _field(states, "q_true")[50:, 0]
    x = x - x.mean()
    sign = np.signbit(x)
    idx = np.nonzero(sign[1:] != sign[:-1])[0]
    crossings = idx + x[idx] / (x[idx] - x[idx + 1])
    measured = 1.0 / (2.0 * np.mean(np.diff(crossings)) * BASE.sampling_period)
    assert len(idx) > 20
    assert measured == pytest.approx(expected, rel=0.05)
    motor = _field(states, "q_motor")
    swing = np.max(np.abs(x))
    assert np.max(np.abs(motor - Q_SYM)) < 0.01 * swing    # the motor side stayed locked


def test_encoder_reads_the_motor_side_of_a_compliant_gear() -> None:
    cfg = BASE.with_overrides({"gear.stiffness": 500.0, "gear.damping": 0.05})
    states = _run(cfg, np.full((150, 3), -0.6))
    res = 2.0 * math.pi / (BASE.encoder.counts_per_rev * BASE.gear.ratio)
    q, motor, arm = _field(states, "q"), _field(states, "q_motor"), _field(states, "q_true")
    assert np.max(np.abs(q - motor)) <= res / 2 + 1e-12
    twist = ETA * 0.6 / 500.0                               # static twist tau / k
    assert np.max(np.abs(motor - arm)) > 5 * res            # the gear twists under load
    assert np.mean(motor[-50:, 0] - arm[-50:, 0]) == pytest.approx(-twist, rel=0.3)


# ------------------------------------------------------------------------ backlash

def _backlash_run(torque: float, steps: int) -> list[MeasuredState]:
    cfg = BASE.with_overrides({"gravity": 0.0, "gear.stiffness": 1000.0,
                               "gear.backlash_deg": 1.0})
    program = np.concatenate([np.full((steps, 3), torque), np.full((steps, 3), -torque),
                              np.zeros((20, 3))])
    return _run(cfg, program)


def test_a_reversal_inside_the_play_moves_the_motor_not_the_arm() -> None:
    torque, steps = 0.002, 20                              # N m, 20 ms each way
    states = _backlash_run(torque, steps)
    arm, motor = _field(states, "q_true"), _field(states, "q_motor")
    np.testing.assert_array_equal(arm, np.broadcast_to(Q_SYM, arm.shape))
    j_motor = MassModel.from_config(BASE).reflected_inertia
    accel = ETA * torque / j_motor
    travel = accel * (steps * BASE.sampling_period) ** 2   # +a for T, -a for T: a T^2
    assert np.max(motor[:, 0] - Q_SYM[0]) == pytest.approx(travel, rel=0.02)
    assert travel < math.radians(1.0) / 2                  # it stayed inside the play
    assert np.max(np.abs(_field(states, "tau_applied"))) == 0.0


def test_a_reversal_beyond_the_play_moves_the_arm() -> None:
    states = _backlash_run(0.2, 20)                        # through the play, past friction
    arm = _field(states, "q_true")
    assert np.max(np.abs(arm - Q_SYM)) > 1e-4


# ------------------------------------------------------------------------ substeps

def _open_loop(substeps: int, steps: int = 300) -> np.ndarray:
    cfg = BASE.with_overrides({"simulation.substeps": substeps})
    t = np.arange(steps) * BASE.sampling_period
    hold = np.array([-0.35, -0.35, -0.35])
    torques = hold + 0.3 * np.sin(2 * math.pi * 3.0 * t)[:, None] * np.array([1.0, -0.5, 0.2])
    return _field(_run(cfg, torques), "q_true")


def test_substeps_converge_to_one_trajectory() -> None:
    reference = _open_loop(32)
    errors = [float(np.max(np.abs(_open_loop(m) - reference))) for m in (1, 2, 4, 8)]
    assert all(b < a for a, b in itertools.pairwise(errors)), errors
    assert errors[-1] < errors[0] / 4, errors               # first order: ~1/m
    assert errors[0] > 1e-7                                 # there was something to converge


def test_plate_follows_the_kinematics_with_substeps() -> None:
    from delta_sim.plant import scenario_reference

    q_d, qd_d, qdd_d = (a[:1500] for a in scenario_reference(BASE, "scenario2"))
    run = track_path(BASE.with_overrides({"simulation.substeps": 4}), q_d, qd_d, qdd_d)
    assert run.rms_mm < 0.5 and not run.faults


# ------------------------------------------------------------------------ Stribeck

def _breakaway(overrides: dict) -> float:
    cfg = BASE.with_overrides({"gravity": 0.0, "friction.viscous": 0.0, **overrides})
    rate = 0.02                                            # N m/s of command
    with DeltaPlant(cfg) as plant:
        state = plant.reset(Q_SYM)
        for k in range(20000):
            state = plant.step(np.full(3, rate * k * BASE.sampling_period))
            if abs(state.qd_true[0]) > 0.05:               # rad/s: well above the creep
                return float(state.tau_applied[0])
    raise AssertionError("no breakaway")


def test_stribeck_breaks_away_at_the_static_torque() -> None:
    static, coulomb = 0.08, BASE.friction.coulomb
    with_stribeck = _breakaway({"friction.static": static,
                                "friction.stribeck_velocity": 0.05})
    assert with_stribeck == pytest.approx(static, rel=0.05)
    coulomb_only = _breakaway({})                          # no hump: it creeps off at F_c
    assert coulomb <= coulomb_only < min(1.15 * coulomb, 0.9 * static)


# ------------------------------------------------------------------------ ripple

def test_torque_spectrum_shows_the_ripple_harmonic() -> None:
    periods, ripple = 7, 0.1
    cfg = BASE.with_overrides({"gravity": 0.0, "friction.coulomb": 0.0,
                               "friction.viscous": 0.5, "motor.torque_ripple": ripple,
                               "motor.ripple_periods_per_rev": periods})
    command = 0.5 / ETA                                    # terminal speed about 1 rad/s
    states = _run(cfg, np.full((600, 3), command))
    tau = _field(states, "tau_applied")[150:, 0]           # past the speed-up
    qd = _field(states, "qd_true")[150:, 0]
    h = BASE.sampling_period
    expected = periods * BASE.gear.ratio * float(np.mean(qd)) / (2.0 * math.pi)
    ac = (tau - tau.mean()) * np.hanning(len(tau))
    spectrum = np.abs(np.fft.rfft(ac, 16 * len(ac)))
    freq = np.fft.rfftfreq(16 * len(ac), h)
    peak = freq[np.argmax(spectrum)]
    assert peak == pytest.approx(expected, rel=0.05)
    amplitude = 2.0 * np.max(spectrum) / np.sum(np.hanning(len(tau)))
    assert amplitude == pytest.approx(ripple * tau.mean(), rel=0.15)
    smooth = _run(BASE.with_overrides({"gravity": 0.0}), np.full((5, 3), command))
    assert np.ptp(_field(smooth, "tau_applied")[1:, 0]) < 1e-12   # none by default


# ------------------------------------------------------------------------ encoder delay

def test_encoder_delay_reports_the_count_of_d_steps_ago() -> None:
    delay = 2
    torques = np.full((30, 3), -0.2)
    now = _field(_run(BASE, torques), "q")
    late_states = _run(BASE.with_overrides({"encoder.delay_steps": delay}), torques)
    late = _field(late_states, "q")
    np.testing.assert_array_equal(late[delay:], now[:-delay])
    np.testing.assert_array_equal(late[:delay], np.broadcast_to(now[0], (delay, 3)))
    np.testing.assert_array_equal(_field(late_states, "q_true"), _field(_run(BASE, torques),
                                                                         "q_true"))


# ------------------------------------------------------------------------ drive torque

def test_drive_torque_is_the_actual_current_before_gear_losses() -> None:
    ideal = _run(BASE, np.full((3, 3), -0.3))
    np.testing.assert_array_equal(ideal[-1].tau_drive, np.full(3, -0.3))   # as commanded
    lagged = _run(BASE.with_overrides({"motor.current_loop_bandwidth_hz": 200.0}),
                  np.full((3, 3), -0.3))
    per_amp = BASE.gear.ratio * BASE.motor.torque_constant
    for s in lagged[1:]:
        np.testing.assert_allclose(s.tau_drive, per_amp * s.current, rtol=1e-15)
        np.testing.assert_allclose(s.tau_applied, ETA * s.tau_drive, rtol=1e-12)
    assert np.all(np.abs(lagged[1].tau_drive) < 0.5 * 0.3)              # still rising
