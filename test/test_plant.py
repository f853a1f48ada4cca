"""The PyBullet Delta plant (delta_sim.plant, delta_sim.model)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from delta_common.config import load_robot, load_scenarios
from delta_common.robot_config import DisturbancesConfig, RobotConfigError, load_robot_config
from delta_common.timebase import step_time
from delta_sim.model import (
    MassModel,
    build_urdf,
    gravity_torque,
    inertia_report,
)
from delta_sim.plant import (
    DeltaPlant,
    Disturbances,
    FidelityRun,
    FrictionStiffnessError,
    InvalidPoseError,
    InvalidTorqueError,
    PlantError,
    PlantNotResetError,
    scenario_reference,
    track_path,
)
from delta_traj.kinematics import DeltaGeometry, forward, inverse
from delta_traj.trajectory import JointReference, PickAndPlaceTrajectory

ROBOT = load_robot()
GEO = DeltaGeometry.from_config(ROBOT)
MASSES = MassModel.from_config(ROBOT)
Q_A = inverse(GEO, load_scenarios()["path"]["point_a"])
M_BAR = 0.001  # [paper Table 2]


@pytest.fixture
def plant():
    p = DeltaPlant(ROBOT)
    yield p
    p.close()


# ---- placing the robot ------------------------------------------------------------------

def test_reset_puts_the_robot_at_rest_with_closed_loops(plant: DeltaPlant) -> None:
    state = plant.reset(Q_A)
    assert state.t == 0.0 and state.k == 0 and state.fault == ""
    np.testing.assert_array_equal(state.q, Q_A)           # encoders homed at q0
    np.testing.assert_allclose(state.q_true, Q_A, atol=1e-12)
    np.testing.assert_array_equal(state.qd_true, np.zeros(3))
    np.testing.assert_allclose(plant.plate_position(), forward(GEO, Q_A), atol=1e-12)
    assert np.max(plant.closure_errors()) < 1e-7          # read from PyBullet's link poses
    assert plant.plate_tilt() < 1e-9


def test_model_is_generated_from_the_config() -> None:
    cfg = copy.deepcopy(ROBOT)
    cfg["geometry"]["forearm"] = 0.215
    cfg["geometry"]["base_radius"] = 0.11
    cfg["masses"]["plate"] = 0.05
    text = build_urdf(cfg)
    assert repr(-0.215 / 2) in text and repr(0.11) in text and repr(0.05) in text
    assert build_urdf(ROBOT) != text
    geo = DeltaGeometry.from_config(cfg)
    q0 = inverse(geo, [0.0, 0.0, 0.0])
    with DeltaPlant(cfg) as other:
        other.reset(q0)
        assert np.max(other.closure_errors()) < 1e-7
        np.testing.assert_allclose(other.plate_position(), forward(geo, q0), atol=1e-12)


def test_gui_without_a_display_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(PlantError, match="display"):
        DeltaPlant(ROBOT, gui=True)


def test_bad_reset_pose_is_rejected(plant: DeltaPlant) -> None:
    with pytest.raises(InvalidPoseError, match="three"):
        plant.reset([1.2, 1.2])
    with pytest.raises(InvalidPoseError, match="finite"):
        plant.reset([1.2, math.nan, 1.2])
    with pytest.raises(InvalidPoseError, match="limits"):
        plant.reset([1.2, 1.2, 2.5])
    with pytest.raises(PlantNotResetError):
        plant.step(np.zeros(3))


@pytest.mark.parametrize("tau", [[0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, math.nan, 0.0],
                                 [math.inf, 0.0, 0.0], "abc", [[0.0, 0.0, 0.0]]])
def test_bad_torque_raises_a_clear_error(plant: DeltaPlant, tau: object) -> None:
    plant.reset(Q_A)
    with pytest.raises(InvalidTorqueError, match="torque command"):
        plant.step(tau)  # type: ignore[arg-type]


# ---- fidelity along the paper's paths ---------------------------------------------------

@pytest.fixture(scope="module", params=["scenario1", "scenario2"])
def path_run(request: pytest.FixtureRequest) -> FidelityRun:
    return track_path(ROBOT, *scenario_reference(ROBOT, request.param))


def test_plate_matches_forward_kinematics_along_the_path(path_run: FidelityRun) -> None:
    assert path_run.faults == []
    assert path_run.tracking_max < 0.05      # the harness really follows the path
    assert path_run.rms_mm < 0.5, path_run.rms_mm
    assert path_run.max_mm < 1.0, path_run.max_mm
    assert len(path_run.error_mm) > 2000      # the whole scenario, not a few steps
    assert path_run.closure_max < 1e-4


def test_plate_does_not_tilt_along_the_path(path_run: FidelityRun) -> None:
    assert path_run.tilt_deg < 0.5


# ---- timing, determinism, faults ----------------------------------------------------------

def test_time_of_step_k_is_the_shared_timebase(plant: DeltaPlant) -> None:
    plant.reset(Q_A)
    hold = gravity_torque(GEO, MASSES, Q_A)
    for k in range(1, 40):
        state = plant.step(hold)
        assert state.t == step_time(k) and state.k == k
    assert plant.time == step_time(39)


def _random_run(seed: int, noise: float, steps: int = 300) -> np.ndarray:
    cfg = copy.deepcopy(ROBOT)
    cfg["encoder"]["noise_std_counts"] = noise
    rng = np.random.default_rng(42)
    out = []
    dist = {"payload_mass": 0.02, "force": {"kind": "sine", "vector": [0.5, 0.0, -1.0],
                                            "frequency": 5.0, "start_time": 0.05}}
    with DeltaPlant(cfg, seed=seed, disturbances=dist) as p:
        for _ in range(2):  # a second reset must reproduce the first run too
            state = p.reset(Q_A)
            hold = gravity_torque(GEO, MASSES, Q_A)
            for _ in range(steps):
                tau = hold + 2.0 * (Q_A - state.q) + rng.normal(0.0, 0.05, 3)
                state = p.step(tau)
                out.append(np.concatenate([state.q, state.q_true, state.qd_true,
                                           state.tau_applied, state.plate]))
            rng = np.random.default_rng(42)
    return np.array(out)


def test_same_seed_and_inputs_give_bit_identical_results() -> None:
    a, b = _random_run(7, 1.5), _random_run(7, 1.5)
    np.testing.assert_array_equal(a, b)
    half = len(a) // 2
    np.testing.assert_array_equal(a[:half], a[half:])      # reset reproduces the run
    c = _random_run(8, 1.5)
    assert not np.array_equal(a[:, :3], c[:, :3])           # the seed drives the noise


def test_measured_angles_are_quantised_encoder_counts(plant: DeltaPlant) -> None:
    res = 2.0 * math.pi / (ROBOT["encoder"]["counts_per_rev"] * ROBOT["gear"]["ratio"])
    plant.reset(Q_A)
    hold = gravity_torque(GEO, MASSES, Q_A)
    for _ in range(200):
        state = plant.step(hold + 0.05)
    counts = (state.q - Q_A) / res
    np.testing.assert_allclose(counts, np.rint(counts), atol=1e-6)
    assert np.all(np.abs(state.q - state.q_true) <= res / 2 + 1e-12)
    assert np.any(np.abs(state.q - Q_A) > 10 * res)         # it moved and was measured


def test_leaving_the_joint_range_is_reported(plant: DeltaPlant) -> None:
    plant.reset(Q_A)
    fault = ""
    for _ in range(3000):
        state = plant.step([0.4, 0.4, 0.4])                # pushes every arm downward
        if state.fault:
            fault = state.fault
            break
    assert "upper limit" in fault
    assert "upper limit" in plant.fault and plant.fault.startswith("t=")


def test_too_sharp_friction_smoothing_is_refused() -> None:
    cfg = copy.deepcopy(ROBOT)
    cfg["friction"]["smoothing_velocity"] = 0.001
    with DeltaPlant(cfg) as p, pytest.raises(FrictionStiffnessError, match="smoothing"):
        p.reset(Q_A)


def test_excessive_speed_is_reported() -> None:
    cfg = copy.deepcopy(ROBOT)
    cfg["joint_limits"]["max_velocity"] = 0.5
    with DeltaPlant(cfg) as p:
        p.reset(Q_A)
        faults = [p.step(np.zeros(3)).fault for _ in range(300)]
    assert any("speed" in f for f in faults)


# ---- actuators in the loop ----------------------------------------------------------------

def test_torque_goes_through_the_actuator_model(plant: DeltaPlant) -> None:
    eta = ROBOT["gear"]["efficiency"]
    cap = eta * ROBOT["gear"]["ratio"] * ROBOT["motor"]["torque_constant"] * \
        ROBOT["motor"]["peak_current"]
    plant.reset(Q_A)
    state = plant.step([0.1, -0.2, 5.0])
    np.testing.assert_allclose(state.tau_applied, [eta * 0.1, eta * -0.2, cap], rtol=1e-12)
    # The drive torque (/joint_states effort, 0x6077): the command itself where the drive
    # delivered it, the limit where it clipped (before the gear's losses).
    assert state.tau_drive[0] == 0.1 and state.tau_drive[1] == -0.2
    assert state.tau_drive[2] == pytest.approx(cap / eta, rel=1e-12)
    state = plant.step(np.zeros(3))
    assert np.all(state.tau_friction * state.qd_true <= 0.0)    # friction opposes motion
    assert np.any(state.tau_friction != 0.0)


# ---- joint-side inertia -------------------------------------------------------------------

@pytest.mark.parametrize("q0", [Q_A, np.array([1.3, 1.58, 1.02]), np.array([1.06, 1.4, 1.2])])
def test_pybullet_inertia_matches_the_analytic_model(q0: np.ndarray) -> None:
    """One step from rest: qd_1 = h M^-1 (tau - g), so a torque change gives M^-1 columns."""
    h = ROBOT["sampling_period"]
    with DeltaPlant(ROBOT) as p:
        p.reset(q0)
        base = p.step(np.zeros(3)).qd_true
        m_inv = np.empty((3, 3))
        for j in range(3):
            p.reset(q0)
            tau = np.zeros(3)
            tau[j] = 0.2
            state = p.step(tau)
            m_inv[:, j] = (state.qd_true - base) / (h * state.tau_applied[j])
        m_model = p.joint_inertia(q0)
    m_pybullet = np.linalg.inv(m_inv)
    np.testing.assert_allclose(m_pybullet, m_model, rtol=0, atol=0.01 * np.max(m_model))


def test_table2_m_bar_meets_the_tde_condition_on_this_plant() -> None:
    q = []
    for scenario in ("scenario1", "scenario2"):
        trajectory = PickAndPlaceTrajectory.from_config(load_scenarios(), scenario)
        t = np.arange(0.0, trajectory.duration, 0.005)
        q.append(JointReference(GEO, trajectory).sample(t)[0])
    report = inertia_report(GEO, MASSES, np.concatenate(q), M_BAR)
    assert report.condition_met
    assert 0.0 < M_BAR < 2.0 * report.eig_min
    assert report.tde_norm_max < 1.0
    # Reflected rotor inertia is part of the upper arm's inertia about the shoulder.
    assert report.diag_min > MASSES.reflected_inertia + MASSES.upper_arm * GEO.upper_arm**2 / 3


# ---- disturbances -------------------------------------------------------------------------

def test_payload_adds_weight_to_the_plate() -> None:
    payload = 0.1
    hold_with = gravity_torque(GEO, MASSES, Q_A, ROBOT["gravity"], payload)
    with DeltaPlant(ROBOT, disturbances={"payload_mass": payload}) as p:
        p.reset(Q_A)
        eta = ROBOT["gear"]["efficiency"]
        drift_with = np.abs(p.step(hold_with / eta).qd_true).max()
        p.reset(Q_A)
        hold_without = gravity_torque(GEO, MASSES, Q_A, ROBOT["gravity"])
        drift_without = np.abs(p.step(hold_without / eta).qd_true).max()
    assert drift_with < 0.1 * drift_without


def test_payload_and_force_start_at_their_times() -> None:
    def run(dist: dict | None) -> np.ndarray:
        with DeltaPlant(ROBOT, disturbances=dist) as p:
            state = p.reset(Q_A)
            hold = gravity_torque(GEO, MASSES, Q_A)
            rows = []
            for _ in range(100):
                state = p.step(hold + 1.0 * (Q_A - state.q_true) - 0.02 * state.qd_true)
                rows.append(state.plate)
            return np.array(rows)

    calm = run(None)
    pushed = run({"force": {"kind": "step", "vector": [0.0, 0.0, -2.0], "start_time": 0.05}})
    loaded = run({"payload_mass": 0.05, "payload_time": 0.03})
    np.testing.assert_array_equal(pushed[:50], calm[:50])   # step k=49 ends at t=0.05
    assert pushed[-1, 2] < calm[-1, 2] - 1e-5                # pushed down
    np.testing.assert_array_equal(loaded[:30], calm[:30])
    assert loaded[-1, 2] < calm[-1, 2] - 1e-5


def test_disturbance_profiles_and_config_errors() -> None:
    defaults = load_robot_config().disturbances

    def merged(override: dict) -> Disturbances:
        return Disturbances.from_config(defaults.merged(override))

    sine = merged({"force": {"kind": "sine", "vector": [0.0, 1.0, 0.0], "frequency": 2.0,
                             "start_time": 0.5, "end_time": 1.0}})
    assert sine.force(0.4) is None and sine.force(1.0) is None
    assert sine.force(0.625)[1] == pytest.approx(1.0)       # quarter period after start
    step = Disturbances.from_config(DisturbancesConfig().merged(
        {"force": {"kind": "step", "vector": [1, 2, 3]}}))
    assert step.force(0.0) == (1.0, 2.0, 3.0)
    assert Disturbances.from_config(defaults).force(1.0) is None
    with pytest.raises(RobotConfigError, match=r"disturbances\.payload\b.*unknown"):
        merged({"payload": 1.0})
    with pytest.raises(RobotConfigError, match=r"disturbances\.force\.kind"):
        merged({"force": {"kind": "ramp"}})
    with pytest.raises(RobotConfigError, match=r"disturbances\.force\.vector"):
        merged({"force": {"kind": "step", "vector": [1, 2]}})
    with pytest.raises(RobotConfigError, match=r"disturbances\.payload_mass"):
        merged({"payload_mass": -1.0})
    with pytest.raises(RobotConfigError, match=r"disturbances\.payload_mass"):
        DeltaPlant(ROBOT, disturbances={"payload_mass": float("nan")})
