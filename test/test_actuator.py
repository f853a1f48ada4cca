"""Drive/motor/gear/friction and encoder models of the plant (delta_sim.actuator)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from delta_common.config import load_robot
from delta_common.robot_config import RobotConfigError
from delta_sim.actuator import (
    ActuatorModel,
    ActuatorParams,
    IncrementalEncoder,
)

ROBOT = load_robot()


@pytest.fixture
def act() -> ActuatorModel:
    return ActuatorModel.from_config(ROBOT)


def test_params_come_from_robot_yaml(act: ActuatorModel) -> None:
    p = act.params
    assert p.torque_constant == ROBOT["motor"]["torque_constant"]
    assert p.ratio == ROBOT["gear"]["ratio"] == 12.0
    assert p.coulomb == ROBOT["friction"]["coulomb"]
    expected = 12.0**2 * (ROBOT["motor"]["rotor_inertia"] + ROBOT["gear"]["gear_inertia"])
    assert p.reflected_inertia == pytest.approx(expected, rel=1e-12)


def test_small_command_passes_with_gear_efficiency(act: ActuatorModel) -> None:
    tau = np.array([0.1, -0.2, 0.0])
    out = act.output_torque(tau, np.zeros(3))
    np.testing.assert_allclose(out, act.params.efficiency * tau, rtol=1e-12)


def test_drive_current_limit_caps_torque(act: ActuatorModel) -> None:
    p = act.params
    out = act.output_torque([50.0, -50.0, 0.5], [0.0, 0.0, 0.0])
    cap = p.efficiency * p.ratio * p.torque_constant * p.peak_current
    np.testing.assert_allclose(out[:2], [cap, -cap], rtol=1e-12)
    assert out[2] == pytest.approx(p.efficiency * 0.5)


def test_drive_torque_is_the_command_bit_for_bit_until_the_limit(act: ActuatorModel) -> None:
    """What the plant reports as delivered (0x6077, before the gear's losses): the command
    itself inside the envelope (a current round trip tau/(N K_t) * K_t N would not be), the
    clipped current times N K_t outside it, and at speed the back-EMF bound."""
    p = act.params
    rng = np.random.default_rng(7)
    tau = rng.uniform(-2.0, 2.0, 1000)  # inside the 2.256 N*m limit at rest
    drive = act.drive_torque(tau, np.zeros_like(tau))
    assert np.array_equal(drive, tau)
    round_trip = act.motor_current(tau, np.zeros_like(tau)) * p.torque_constant * p.ratio
    assert not np.array_equal(round_trip, tau)  # why the command is reported, not i*K_t*N
    limit = p.peak_current * p.torque_constant * p.ratio
    np.testing.assert_allclose(act.drive_torque([50.0, -50.0], [0.0, 0.0]), [limit, -limit],
                               rtol=1e-15)
    qd = 0.8 * p.supply_voltage / (p.torque_constant * p.ratio)
    upper = act.current_bounds([qd])[1][0]
    assert act.drive_torque([10.0], [qd])[0] == pytest.approx(
        upper * p.torque_constant * p.ratio, rel=1e-15)
    assert act.drive_torque([10.0], [qd])[0] * p.efficiency == pytest.approx(
        act.output_torque([10.0], [qd])[0], rel=1e-12)


def test_available_torque_falls_with_speed_back_emf(act: ActuatorModel) -> None:
    p = act.params
    no_load = p.supply_voltage / (p.torque_constant * p.ratio)  # joint rad/s
    speeds = np.linspace(0.0, no_load, 50)
    _, upper = act.torque_envelope(speeds)
    assert np.all(np.diff(upper) <= 1e-12)
    assert upper[0] > 0.5 and upper[-1] == pytest.approx(0.0, abs=1e-9)
    # Beyond the current-limit knee the bound is exactly the voltage-limited current.
    qd = 0.8 * no_load
    i_max = (p.supply_voltage - p.torque_constant * p.ratio * qd) / p.resistance
    assert i_max < p.peak_current
    assert act.output_torque([10.0], [qd])[0] == pytest.approx(p.torque_per_amp * i_max)


def test_beyond_no_load_speed_the_motor_brakes(act: ActuatorModel) -> None:
    p = act.params
    qd = 1.5 * p.supply_voltage / (p.torque_constant * p.ratio)
    assert act.output_torque([10.0], [qd])[0] < 0.0
    assert act.output_torque([-10.0], [-qd])[0] > 0.0


def test_friction_opposes_motion(act: ActuatorModel) -> None:
    p = act.params
    f = act.friction_torque([0.0, 2.0, -2.0])
    assert f[0] == 0.0
    assert f[1] == pytest.approx(-(p.coulomb + 2.0 * p.viscous), rel=1e-9)
    assert f[2] == pytest.approx(p.coulomb + 2.0 * p.viscous, rel=1e-9)


def test_fast_path_equals_vector_path(act: ActuatorModel) -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        tau = rng.normal(0.0, 1.0, 3)
        qd = rng.normal(0.0, 40.0, 3)
        current, out, fric, drive = act.joint_torques(tau.tolist(), qd.tolist())
        np.testing.assert_allclose(current, act.motor_current(tau, qd), rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(out, act.output_torque(tau, qd), rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(fric, act.friction_torque(qd), rtol=1e-13, atol=1e-15)
        np.testing.assert_array_equal(drive, act.drive_torque(tau, qd))


@pytest.mark.parametrize(("section", "key", "value"), [
    ("motor", "resistance", -1.0),
    ("motor", "torque_constant", "abc"),
    ("gear", "efficiency", 1.2),
    ("friction", "smoothing_velocity", 0.0),
])
def test_bad_actuator_config_is_rejected(section: str, key: str, value: object) -> None:
    cfg = copy.deepcopy(ROBOT)
    cfg[section][key] = value
    with pytest.raises(RobotConfigError, match=key):
        ActuatorParams.from_config(cfg)


def test_missing_actuator_key_is_named() -> None:
    cfg = copy.deepcopy(ROBOT)
    del cfg["motor"]["supply_voltage"]
    with pytest.raises(RobotConfigError, match=r"motor\.supply_voltage"):
        ActuatorParams.from_config(cfg)


def test_encoder_quantises_incrementally_from_home() -> None:
    enc = IncrementalEncoder.from_config(ROBOT)
    res = 2.0 * math.pi / (ROBOT["encoder"]["counts_per_rev"] * ROBOT["gear"]["ratio"])
    assert enc.resolution == pytest.approx(res, rel=1e-15)
    home = np.array([1.1, 1.234567, 1.3])
    enc.home(home)
    np.testing.assert_array_equal(enc.measure(home), home)
    rng = np.random.default_rng(0)
    q = home + rng.uniform(-0.3, 0.3, (500, 3))
    meas = np.array([enc.measure(qi) for qi in q])
    assert np.max(np.abs(meas - q)) <= res / 2 + 1e-12
    counts = (meas - home) / res
    np.testing.assert_allclose(counts, np.rint(counts), atol=1e-6)
    assert len(np.unique(np.round(meas[:, 0], 12))) > 100  # not stuck, really measuring


def test_encoder_noise_is_seeded() -> None:
    cfg = copy.deepcopy(ROBOT)
    cfg["encoder"]["noise_std_counts"] = 2.0
    q = np.array([1.2, 1.3, 1.4])
    runs = []
    for seed in (5, 5, 6):
        enc = IncrementalEncoder.from_config(cfg, seed=seed)
        enc.home(q - 0.01)
        runs.append(np.array([enc.measure(q) for _ in range(50)]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])
    res = 2.0 * math.pi / (cfg["encoder"]["counts_per_rev"] * cfg["gear"]["ratio"])
    assert 1.0 * res < np.std(runs[0][:, 0]) < 4.0 * res  # about 2 counts, as configured


def test_bad_encoder_config_is_rejected() -> None:
    cfg = copy.deepcopy(ROBOT)
    cfg["encoder"]["counts_per_rev"] = 4096.5
    with pytest.raises(RobotConfigError, match="counts_per_rev"):
        IncrementalEncoder.from_config(cfg)
    with pytest.raises(RobotConfigError, match="noise_std_counts"):
        IncrementalEncoder(4096, 12.0, noise_std_counts=-1.0)
