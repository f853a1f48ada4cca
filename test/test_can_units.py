"""Unit conversion of the CAN bridge (delta_can.units), both ways, property-style."""

from __future__ import annotations

import math

import numpy as np
import pytest

from delta_can.units import INT16_MAX, DriveUnits, UnitConversionError
from delta_common.config import ConfigError, load_robot

ROBOT = load_robot()
RNG_SEED = 20260601


@pytest.fixture(scope="module")
def units() -> DriveUnits:
    return DriveUnits.from_robot_config(ROBOT)


def test_scales_come_from_robot_yaml(units: DriveUnits) -> None:
    cpr = ROBOT["encoder"]["counts_per_rev"]
    ratio = ROBOT["gear"]["ratio"]
    rated = ROBOT["motor"]["rated_torque"]
    assert units.rad_per_count == pytest.approx(2 * math.pi / (cpr * ratio), rel=1e-15)
    # Default command path: the simulator's nominal conversion (no efficiency).
    assert units.command_torque_per_permille == pytest.approx(ratio * rated / 1000, rel=1e-15)
    assert units.output_torque_per_permille == pytest.approx(
        ratio * ROBOT["gear"]["efficiency"] * rated / 1000, rel=1e-15)
    peak = ROBOT["motor"]["peak_current"] * ROBOT["motor"]["torque_constant"]
    assert units.max_torque_permille == math.floor(1000 * peak / rated)


def test_counts_to_joint_and_back_is_identity(units: DriveUnits) -> None:
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(200):
        counts = rng.integers(-2_000_000, 2_000_000, size=3)
        q = units.counts_to_joint(counts)
        np.testing.assert_array_equal(units.joint_to_counts(q), counts)


def test_joint_to_counts_error_is_below_half_a_count(units: DriveUnits) -> None:
    rng = np.random.default_rng(RNG_SEED + 1)
    for _ in range(200):
        q = rng.uniform(-4.0, 4.0, size=3)
        back = units.counts_to_joint(units.joint_to_counts(q))
        assert np.all(np.abs(back - q) <= 0.5 * units.rad_per_count + 1e-15)


def test_one_joint_turn_is_ratio_motor_turns(units: DriveUnits) -> None:
    counts = units.joint_to_counts([2 * math.pi, 0.0, -2 * math.pi])
    cpr, ratio = ROBOT["encoder"]["counts_per_rev"], ROBOT["gear"]["ratio"]
    np.testing.assert_array_equal(counts, [cpr * ratio, 0, -cpr * ratio])


def test_velocity_both_ways(units: DriveUnits) -> None:
    rng = np.random.default_rng(RNG_SEED + 2)
    for _ in range(200):
        v = rng.integers(-500_000, 500_000, size=3)
        np.testing.assert_array_equal(units.joint_to_velocity(units.velocity_to_joint(v)), v)
        qd = rng.uniform(-30.0, 30.0, size=3)
        back = units.velocity_to_joint(units.joint_to_velocity(qd))
        assert np.all(np.abs(back - qd) <= 0.5 * units.rad_per_count + 1e-12)


def test_torque_command_both_ways_and_clamp(units: DriveUnits) -> None:
    rng = np.random.default_rng(RNG_SEED + 3)
    limit = units.max_torque_permille
    for _ in range(300):
        permille = rng.integers(-limit, limit + 1, size=3)
        tau = units.permille_to_command_torque(permille)
        again, clamped = units.joint_torque_to_permille(tau)
        np.testing.assert_array_equal(again, permille)
        assert not clamped.any()
        tau = rng.uniform(-2.0, 2.0, size=3) * units.max_joint_torque
        permille, clamped = units.joint_torque_to_permille(tau)
        assert np.all(np.abs(permille) <= limit)
        np.testing.assert_array_equal(clamped, np.abs(tau) > units.max_joint_torque)
        inside = ~clamped
        back = units.permille_to_command_torque(permille)
        assert np.all(np.abs(back[inside] - tau[inside])
                      <= 0.5 * units.command_torque_per_permille + 1e-15)
        np.testing.assert_allclose(np.abs(back[clamped]), units.max_joint_torque, rtol=1e-12)


def test_applied_torque_includes_gear_efficiency(units: DriveUnits) -> None:
    eta = ROBOT["gear"]["efficiency"]
    permille = np.array([1000, -500, 0])
    np.testing.assert_allclose(units.permille_to_output_torque(permille),
                               eta * units.permille_to_command_torque(permille), rtol=1e-15)
    compensated = DriveUnits.from_robot_config(ROBOT, compensate_efficiency=True)
    # With compensation a command comes out of the gear unchanged.
    tau = np.array([0.3, -0.2, 0.05])
    out = compensated.permille_to_output_torque(compensated.joint_torque_to_permille(tau)[0])
    assert np.all(np.abs(out - tau) <= compensated.output_torque_per_permille)


def test_direction_and_offset_invert(units: DriveUnits) -> None:
    flipped = DriveUnits.from_robot_config(ROBOT, direction=[1, -1, 1],
                                           position_offset=[0.5, 1.0, -0.25])
    q = np.array([1.1, 1.2, 1.3])
    counts = flipped.joint_to_counts(q)
    plain = units.joint_to_counts(q - np.array([0.5, 1.0, -0.25]))
    np.testing.assert_array_equal(counts, plain * np.array([1, -1, 1]))
    np.testing.assert_allclose(flipped.counts_to_joint(counts), q,
                               atol=0.5 * units.rad_per_count)
    permille, _ = flipped.joint_torque_to_permille([0.1, 0.1, 0.1])
    assert permille[1] == -permille[0]


def test_bad_values_are_refused(units: DriveUnits) -> None:
    with pytest.raises(UnitConversionError):
        units.joint_torque_to_permille([0.0, math.nan, 0.0])
    with pytest.raises(UnitConversionError):
        units.joint_to_counts([0.0, math.inf, 0.0])
    with pytest.raises(UnitConversionError):
        units.counts_to_joint([1, 2])
    with pytest.raises(ConfigError):
        DriveUnits.from_robot_config(ROBOT, direction=[1, 0, 1])
    with pytest.raises(ConfigError):
        DriveUnits.from_robot_config(ROBOT, max_torque_permille=INT16_MAX + 1)
    bad = {**ROBOT, "encoder": {**ROBOT["encoder"], "counts_per_rev": 0}}
    with pytest.raises(ConfigError):
        DriveUnits.from_robot_config(bad)
