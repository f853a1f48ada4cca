"""The CiA 402 state machine on both sides and the independent-joint plant (no CAN)."""

from __future__ import annotations

import numpy as np
import pytest
from canopen.profiles.p402 import State402

from delta_can import drive_model as dm
from delta_can.bridge import cia402_state, controlword_towards_enabled
from delta_common.config import load_robot

ROBOT = load_robot()


def powered_machine() -> dm.Cia402StateMachine:
    machine = dm.Cia402StateMachine()
    assert machine.state == dm.NOT_READY_TO_SWITCH_ON
    machine.apply_controlword(0)
    assert machine.state == dm.SWITCH_ON_DISABLED
    return machine


def test_enable_sequence_with_canopen_controlwords() -> None:
    machine = powered_machine()
    path = [dm.READY_TO_SWITCH_ON, dm.SWITCHED_ON, dm.OPERATION_ENABLED]
    state = machine.state
    for target in path:
        machine.apply_controlword(State402.TRANSITIONTABLE[(state, target)])
        assert machine.state == target
        # The drive's statusword decodes to the same state on the bridge side.
        assert cia402_state(machine.statusword) == target
        state = target
    assert machine.torque_enabled
    assert machine.statusword & dm.SW_VOLTAGE_ENABLED


def test_quick_stop_and_back() -> None:
    machine = powered_machine()
    for cw in (0x06, 0x07, 0x0F):
        machine.apply_controlword(cw)
    machine.apply_controlword(State402.CW_QUICK_STOP)
    assert machine.state == dm.QUICK_STOP_ACTIVE
    assert cia402_state(machine.statusword) == "QUICK STOP ACTIVE"
    assert not machine.torque_enabled
    assert not machine.statusword & dm.SW_QUICK_STOP  # bit 5 low while quick stopping
    machine.apply_controlword(State402.CW_OPERATION_ENABLED)  # transition 16
    assert machine.state == dm.OPERATION_ENABLED
    machine.apply_controlword(State402.CW_DISABLE_VOLTAGE)  # transition 9
    assert machine.state == dm.SWITCH_ON_DISABLED


def test_fault_needs_a_rising_edge_of_fault_reset() -> None:
    machine = powered_machine()
    for cw in (0x06, 0x07, 0x0F):
        machine.apply_controlword(cw)
    machine.apply_controlword(0x80)  # bit 7 high before the fault: no edge later
    machine.raise_fault(0x2310)
    assert machine.state == dm.FAULT
    assert machine.statusword & dm.SW_FAULT
    assert cia402_state(machine.statusword) == "FAULT"
    machine.apply_controlword(0x8F)  # bit 7 still high: no rising edge
    assert machine.state == dm.FAULT
    machine.apply_controlword(0x00)
    machine.apply_controlword(0x80)  # rising edge: transition 15
    assert machine.state == dm.SWITCH_ON_DISABLED
    assert machine.fault_code == 0
    with pytest.raises(dm.DriveModelError):
        machine.raise_fault(0)


@pytest.mark.parametrize("start", [
    dm.SWITCH_ON_DISABLED, dm.READY_TO_SWITCH_ON, dm.SWITCHED_ON, dm.OPERATION_ENABLED,
    dm.QUICK_STOP_ACTIVE, dm.FAULT,
])
def test_bridge_controlwords_reach_operation_enabled_from_any_state(start: str) -> None:
    machine = powered_machine()
    machine.state = start
    if start == dm.FAULT:
        machine.fault_code = 0x1000
    last_cw = 0
    for _ in range(6):
        last_cw = controlword_towards_enabled(cia402_state(machine.statusword), last_cw)
        machine.apply_controlword(last_cw)
        if machine.state == dm.OPERATION_ENABLED:
            break
    assert machine.state == dm.OPERATION_ENABLED


def test_plant_holds_under_gravity_compensation_and_falls_without() -> None:
    plant = dm.IndependentJointPlant.from_robot_config(ROBOT)
    p = plant.params
    assert 0.005 < p.inertia < 0.02  # kg m^2, the lumped arm (~0.011)
    q0 = np.array([1.0, 1.2, 1.4])
    plant.reset(q0)
    hold = -p.gravity_moment * np.cos(q0)
    for _ in range(200):
        sample = plant.step(hold, 0.001)
    np.testing.assert_allclose(sample.q, q0, atol=1e-9)
    plant.reset(q0)
    for _ in range(100):
        sample = plant.step(np.zeros(3), 0.001)
    assert np.all(sample.q > q0)  # gravity increases the angle below the horizontal
    for _ in range(5000):
        sample = plant.step(np.zeros(3), 0.001)
    # Hanging arm: rests near vertical, inside the Coulomb band |G cos q| <= tau_c.
    band = np.arcsin(p.coulomb / p.gravity_moment)
    assert np.all(np.abs(sample.q - np.pi / 2) <= band + 0.01)
    for _ in range(1000):
        sample = plant.step(np.full(3, 1.0), 0.001)
    np.testing.assert_allclose(sample.q, p.upper_limit)  # stops hard at the joint limit
    np.testing.assert_allclose(sample.qd, 0.0)
    with pytest.raises(dm.DriveModelError):
        plant.step([0.0, np.nan, 0.0], 0.001)
