"""Issue 13, NumPy core: τ_{t-L} is the torque applied, histories follow the stamps.

* Where nothing saturates and no sample is missed, the default (``tde_torque: applied``,
  fed the plant's reported drive torque) gives the first wave's law (``commanded``, the
  paper's literal eq. 5) bit for bit, on both scenarios, for TDCFOS and TDCIOS.
* Saturation (headless, lower ``motor.peak_current``): the command stays within the
  drive's limit and the running sum of eq. 27 stays bounded; the law keeps its memory
  of the error built while the drive could not deliver (``tde_carry``).
* Gaps: a sequence with missing stamps gives, after the gap, the commands of the
  gap-free sequence (the histories are filled on the real time grid, ``N̂`` is held
  while its stencil spans the gap); read as consecutive samples (the first wave) the
  same gap kicks the command.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from numpy.typing import NDArray

from delta_common.config import load_robot
from delta_common.robot_config import as_robot_config
from delta_control.fractional import StreamingGL
from delta_control.laws import (
    ControllerInputError,
    ControllerParameterError,
    ControllerParams,
    make_law,
)
from delta_control.tde import TimeDelayEstimator
from delta_experiment.headless import run_episode

MS = 1_000_000
ROBOT = load_robot()
LAWS = ("tdcfos", "tdcios")


def _robot_with_peak_current(amps: float) -> dict:
    cfg = copy.deepcopy(ROBOT)
    cfg["motor"]["peak_current"] = amps
    return cfg


# --- parameters ------------------------------------------------------------------------------


def test_torque_limit_defaults_to_the_drive_limit_of_robot_yaml() -> None:
    params = ControllerParams()
    motor = ROBOT["motor"]
    expected = motor["peak_current"] * motor["torque_constant"] * ROBOT["gear"]["ratio"]
    np.testing.assert_allclose(params.torque_limit, [expected] * 3, rtol=1e-15)
    assert as_robot_config().drive_torque_limit == pytest.approx(expected, rel=1e-15)
    assert params.tde_torque == "applied"
    assert params.tde_carry >= 0.0
    # The controller's belief about the plant's watchdog is the simulator's default.
    from delta_sim.node import SIMULATOR_PARAMS

    watchdog = next(p for p in SIMULATOR_PARAMS if p.name == "watchdog_timeout")
    assert params.command_timeout == watchdog.default


@pytest.mark.parametrize(("name", "value"), [
    ("tde_torque", "measured"), ("torque_limit", [1.0, -1.0, 1.0]), ("torque_limit", 0.0),
    ("command_timeout", 0.0), ("tde_carry", -1.0), ("tde_carry", math.nan),
])
def test_bad_tde_parameters_are_refused(name: str, value: object) -> None:
    with pytest.raises(ControllerParameterError, match=name):
        ControllerParams(**{name: value})


# --- unchanged where nothing saturates -------------------------------------------------------


@pytest.fixture(scope="module")
def default_and_literal_runs() -> dict[tuple[str, str], tuple]:
    literal = ControllerParams(tde_torque="commanded")
    return {(law, scenario): (run_episode(law, scenario), run_episode(law, scenario,
                                                                      params=literal))
            for law in LAWS for scenario in ("scenario1", "scenario2")}


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("scenario", ["scenario1", "scenario2"])
def test_law_unchanged_to_the_last_digit_where_nothing_saturates(
        default_and_literal_runs: dict, law: str, scenario: str) -> None:
    applied, literal = default_and_literal_runs[(law, scenario)]
    # Nothing saturated: the plant reported every command back bit for bit ...
    assert np.array_equal(applied.tau_drive[1:], applied.tau[:-1])
    assert np.abs(applied.tau).max() < ControllerParams().torque_limit[0]
    # ... so the default law is the first wave's, to the last digit.
    assert np.array_equal(applied.tau, literal.tau)
    assert np.array_equal(applied.q, literal.q)
    assert applied.metrics.rmse_norm == literal.metrics.rmse_norm
    assert applied.metrics.mae_max == literal.metrics.mae_max


# --- saturation (headless, the real plant) ---------------------------------------------------


_SATURATION_RUNS: dict[tuple, tuple] = {}


def _saturation_run(law: str, amps: float, **changes: object):
    key = (law, amps, tuple(sorted(changes.items())))
    if key not in _SATURATION_RUNS:
        _SATURATION_RUNS[key] = _new_saturation_run(law, amps, **changes)
    return _SATURATION_RUNS[key]


def _new_saturation_run(law: str, amps: float, **changes: object):
    cfg = _robot_with_peak_current(amps)
    limit = as_robot_config(cfg).drive_torque_limit
    params = ControllerParams(torque_limit=limit, **changes)
    law_object = make_law(law, params)
    sums, delayed = [], []

    class Recording:  # records the law's running sum (eq. 27 before the clip) per step
        def __init__(self) -> None:
            self.inner = law_object

        def __getattr__(self, name: str):
            return getattr(self.inner, name)

        def step(self, *args, **kwargs):
            tau = self.inner.step(*args, **kwargs)
            sums.append(np.abs(self.inner._tde.torque_law).max())
            delayed.append(np.abs(self.inner._tde.torque_delayed).max())
            return tau

    import delta_experiment.headless as headless

    original = headless.make_law
    headless.make_law = lambda name, p: Recording()
    try:
        record = run_episode(law, "scenario1", robot_cfg=cfg, params=params)
    finally:
        headless.make_law = original
    return record, limit, max(sums), max(delayed), params


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("amps", [3.0, 2.0])
def test_saturated_drive_does_not_wind_the_law_up(law: str, amps: float) -> None:
    record, limit, largest_sum, largest_delayed, params = _saturation_run(law, amps)
    assert not record.fault
    assert np.abs(record.tau).max() <= 1.2 * limit
    assert np.abs(record.tau_drive).max() > 0.99 * limit  # the drive did saturate
    # τ_{t-L} is the applied torque plus the bounded carry, so the running sum of eq. 27
    # is that plus one step's increment: the first wave's reached 441-1187 limits at 2 A.
    assert largest_delayed <= (1.0 + params.tde_carry) * limit * (1 + 1e-12)
    assert largest_sum < 50 * limit
    if amps == 3.0:
        # Transient saturation: the carried memory brings the error back at once
        # (measured 3.2e-4 and 3.5e-4 rad; without the carry 1.5e-2 and 4.3e-3 rad).
        assert record.metrics.rmse_norm < 1e-3


@pytest.mark.xfail(strict=True, reason="infeasible on this plant: at 2 A the drive cannot "
                   "hold the arms against gravity for 18-29 % of scenario 1; a model-based "
                   "oracle (feed-forward M(q_d) q̈_d + g(q_d), stiff PD on the true state) "
                   "reaches only 2.6e-2 rad (docs/control.md)")
def test_rmse_norm_at_2_amperes_below_5e_3() -> None:
    record, *_ = _saturation_run("tdcfos", 2.0)
    assert record.metrics.rmse_norm < 5e-3


def test_without_the_carry_the_law_forgets_the_error_of_a_saturation() -> None:
    """The reason for ``tde_carry``: with the applied torque alone the error built while
    the drive was clipping stays (only ``k_p sign(s)`` brings it back, seconds)."""
    with_carry, *_ = _saturation_run("tdcfos", 3.0)
    without, *_ = _saturation_run("tdcfos", 3.0, tde_carry=0.0)
    assert without.metrics.rmse_norm > 10 * with_carry.metrics.rmse_norm


# --- what τ_{t-L} is --------------------------------------------------------------------------


def _estimator(**kwargs: object) -> TimeDelayEstimator:
    options = {"torque_source": "applied", "torque_limit": [1.0] * 3,
               "command_timeout": 0.005, "carry_limit": [2.0] * 3, **kwargs}
    tde = TimeDelayEstimator([0.001] * 3, 0.001, 3, **options)
    tde.reset(np.zeros(3))
    return tde


def test_delayed_torque_is_the_reported_torque_plus_the_bounded_carry() -> None:
    tde = _estimator()
    q = np.zeros(3)
    tde.update(q)
    command = tde.torque(np.array([500.0, -5000.0, 100.0]))  # law torque 0.5, -5, 0.1 N*m
    np.testing.assert_array_equal(command, [0.5, -1.0, 0.1])  # clipped to the limit
    tde.update(q, applied=np.array([0.5, -0.8, 0.0]))  # the drive gave less on joints 2, 3
    # joint 1 delivered: carry +0.0; joint 2: -5 - (-0.8) = -4.2, carried at most -2;
    # joint 3 watchdog-zeroed: 0.1 carried.
    np.testing.assert_array_equal(tde.torque_delayed, [0.5, -2.8, 0.1])


def test_without_a_report_the_last_command_sent_then_zero_past_the_watchdog() -> None:
    tde = _estimator(carry_limit=[0.0] * 3)
    q = np.zeros(3)
    tde.update(q)
    tde.torque(np.array([300.0, 300.0, 300.0]))  # 0.3 N*m sent
    tde.update(q, periods=1)
    np.testing.assert_array_equal(tde.torque_delayed, [0.3] * 3)
    tde.torque(np.array([300.0, 300.0, 300.0]), sent=False)  # observed only: not sent
    tde.update(q, periods=5)  # the period that ended now started 5 ms after the command
    np.testing.assert_array_equal(tde.torque_delayed, [0.3] * 3)
    tde.update(q, periods=1)  # started 6 ms after it: the watchdog applied zero
    np.testing.assert_array_equal(tde.torque_delayed, [0.0] * 3)


def test_commanded_is_the_literal_previous_torque_unclipped() -> None:
    tde = _estimator(torque_source="commanded")
    q = np.zeros(3)
    tde.update(q)
    command = tde.torque(np.array([5000.0, 0.0, 0.0]))
    assert command[0] == 5.0  # not clipped
    tde.update(q, applied=np.array([1.0, 0.0, 0.0]))  # ignored
    assert tde.torque_delayed[0] == 5.0


# --- gaps ------------------------------------------------------------------------------------


def test_streaming_gl_fills_a_gap_on_the_straight_line() -> None:
    gl_gap = StreamingGL((0.9, 1.1), 50, 0.001, 3)
    gl_full = StreamingGL((0.9, 1.1), 50, 0.001, 3)
    rng = np.random.default_rng(3)
    before = rng.normal(size=(20, 3))
    for x in before:
        gl_gap.push(x)
        gl_full.push(x)
    target = rng.normal(size=3)
    missing = 7
    for j in range(1, missing + 1):
        gl_full.push(before[-1] + j * (target - before[-1]) / (missing + 1))
    gl_full.push(target)
    zero = np.zeros(3)
    gl_gap.push_difference(target, zero, missing=missing)
    np.testing.assert_allclose(gl_gap.latest(), gl_full.latest(), rtol=1e-12, atol=1e-9)
    # A gap longer than the memory writes only the window (the line from target to
    # target: the whole window holds target, as a history reset to it).
    gl_gap.push_difference(target, zero, missing=10**9)
    gl_full.reset(target)
    gl_full.push(target)
    np.testing.assert_allclose(gl_gap.latest(), gl_full.latest(), rtol=1e-12, atol=1e-9)


def test_estimator_holds_n_hat_while_the_second_difference_spans_a_gap() -> None:
    tde = _estimator()
    t = np.arange(10) * 0.001
    q = 0.5 * 30.0 * t[:, None] ** 2 * np.ones(3)  # constant acceleration 30 rad/s^2
    for k in range(4):
        tde.update(q[k], applied=np.zeros(3))
    held = tde.n_hat.copy()
    np.testing.assert_allclose(held, 30.0, rtol=1e-6)
    tde.update(q[7], applied=np.zeros(3), periods=4)  # samples 4, 5, 6 missing
    np.testing.assert_allclose(tde.velocity, (q[7] - q[3]) / 0.004, rtol=1e-12)
    np.testing.assert_array_equal(tde.n_hat, held)
    tde.update(q[8], applied=np.zeros(3))
    np.testing.assert_array_equal(tde.n_hat, held)  # stencil q6 (filled), q7, q8
    tde.update(q[9], applied=np.zeros(3))
    np.testing.assert_allclose(tde.n_hat, 30.0, rtol=1e-6)  # real samples again


def _recorded_inputs(law: str, steps: int) -> list[tuple]:
    """An input sequence from the real plant: (q, q_d, q̇_d, q̈_d, drive torque) per step."""
    record = run_episode(law, "scenario1", max_steps=steps)
    from delta_common.config import load_scenarios
    from delta_common.timebase import step_time
    from delta_traj.kinematics import DeltaGeometry
    from delta_traj.trajectory import JointReference, PickAndPlaceTrajectory

    reference = JointReference(DeltaGeometry.from_config(ROBOT),
                               PickAndPlaceTrajectory.from_config(load_scenarios(), "scenario1"))
    return [(record.q[k], *reference.sample(step_time(k)), record.tau_drive[k])
            for k in range(steps)]


@pytest.mark.parametrize("law", LAWS)
def test_a_gap_leaves_no_offset_the_command_rejoins_the_gap_free_run(law: str) -> None:
    """The same recorded sequence, once whole and once with 3 samples missing at ~0.6 s
    (in motion); the applied torque alone (``tde_carry 0``) isolates the histories."""
    params = ControllerParams(tde_carry=0.0)
    inputs = _recorded_inputs(law, 700)
    gap = range(600, 603)
    whole, gappy, consecutive = (make_law(law, params) for _ in range(3))
    for item in (whole, gappy, consecutive):
        item.reset(inputs[0][0])
    tau_whole, tau_gappy, tau_consecutive = {}, {}, {}
    for k, (q, q_d, qd_d, qdd_d, effort) in enumerate(inputs):
        tau_whole[k] = whole.step(q, q_d, qd_d, qdd_d, tau_applied=effort, stamp_ns=k * MS)
        if k in gap:
            continue
        tau_gappy[k] = gappy.step(q, q_d, qd_d, qdd_d, tau_applied=effort, stamp_ns=k * MS)
        tau_consecutive[k] = consecutive.step(q, q_d, qd_d, qdd_d, tau_applied=effort)
    after = [k for k in range(603, 700)]
    deviation = np.array([np.abs(tau_gappy[k] - tau_whole[k]).max() for k in after])
    kick = np.array([np.abs(tau_consecutive[k] - tau_whole[k]).max() for k in after])
    ripple = np.abs(np.diff(np.array([tau_whole[k] for k in after]), axis=0)).max()
    # Right after the gap: within the command's own step-to-step ripple (N̂ held, ė over
    # the real interval); read as consecutive, the gap kicks by far more.
    assert deviation[:3].max() < ripple
    assert kick[:3].max() > 5 * deviation[:3].max()
    # From the third sample on the stencils hold real samples again: TDCIOS is back on
    # the gap-free commands exactly, TDCFOS within its GL memory's tail of the filled e.
    if law == "tdcios":
        assert deviation[3:].max() == 0.0
    else:
        assert deviation[3:].max() < 0.05 * ripple
        assert deviation[-10:].max() < 0.2 * deviation[3:13].max() + 1e-12
    assert np.array_equal(tau_gappy[602 - 3], tau_whole[602 - 3])


def test_samples_out_of_stamp_order_are_refused_without_touching_the_law() -> None:
    law = make_law("tdcfos")
    q = np.array([1.0, 1.2, 0.9])
    zero = np.zeros(3)
    law.reset(q)
    law.step(q, q, zero, zero, stamp_ns=10 * MS)
    before = law.step(q, q, zero, zero, stamp_ns=11 * MS)
    for stamp in (11 * MS, 5 * MS):
        with pytest.raises(ControllerInputError, match="stamp order"):
            law.step(q, q, zero, zero, stamp_ns=stamp)
    twin = make_law("tdcfos")
    twin.reset(q)
    twin.step(q, q, zero, zero, stamp_ns=10 * MS)
    twin.step(q, q, zero, zero, stamp_ns=11 * MS)
    np.testing.assert_array_equal(law.step(q, q, zero, zero, stamp_ns=12 * MS),
                                  twin.step(q, q, zero, zero, stamp_ns=12 * MS))
    assert np.all(np.isfinite(before))


def test_observed_samples_advance_the_memory_like_answered_ones() -> None:
    """A realtime node answers only the newest of a backlog: observing the others keeps
    the law's state identical to answering every one (only what was sent differs)."""
    inputs = _recorded_inputs("tdcfos", 120)
    answered, observed = make_law("tdcfos"), make_law("tdcfos")
    for item in (answered, observed):
        item.reset(inputs[0][0])
    for k, (q, q_d, qd_d, qdd_d, effort) in enumerate(inputs):
        tau = answered.step(q, q_d, qd_d, qdd_d, tau_applied=effort, stamp_ns=k * MS)
        if k % 10 == 9:
            np.testing.assert_array_equal(
                observed.step(q, q_d, qd_d, qdd_d, tau_applied=effort, stamp_ns=k * MS), tau)
        else:
            observed.observe(q, q_d, qd_d, qdd_d, tau_applied=effort, stamp_ns=k * MS)


def _starved_episode(law_name: str, stops: list[tuple[int, int]], steps: int, *,
                     observe_backlog: bool = True) -> NDArray[np.float64]:
    """Headless, the realtime graph's starvation made exact: no command is sent for the
    steps strictly inside each ``(first, last)`` stop; the plant holds the last command
    for its watchdog (the simulator's 5 ms), then applies zero; on resume the controller
    takes the stop's states (their reported drive torque) with :meth:`observe`, then
    answers the newest. Returns the largest joint error |q_d - q| per step."""
    from delta_common.config import load_scenarios
    from delta_common.robot_config import load_robot_config
    from delta_common.timebase import step_time
    from delta_sim.plant import DeltaPlant
    from delta_traj.trajectory import JointReference, PickAndPlaceTrajectory, path_start_joints

    robot = load_robot_config()
    scenarios = load_scenarios()
    scenarios["path"]["cycles"] = 3
    law = make_law(law_name, ControllerParams.from_ros_params_file().replace(
        torque_limit=robot.drive_torque_limit))
    plant = DeltaPlant(robot)
    reference = JointReference(plant.geometry,
                               PickAndPlaceTrajectory.from_config(scenarios, "scenario1"))
    state = plant.reset(path_start_joints(plant.geometry, scenarios))
    law.reset(state.q)
    watchdog_steps = 5
    errors, backlog = np.empty(steps), []
    held, age = np.zeros(3), 0
    try:
        for k in range(steps):
            sample = reference.sample(step_time(k))
            errors[k] = np.max(np.abs(sample[0] - state.q))
            if any(first < k < last for first, last in stops):
                backlog.append((state.q, *sample, state.tau_drive, k * MS))
                age += 1
                torque = held if age <= watchdog_steps else np.zeros(3)
            else:
                for q, q_d, qd_d, qdd_d, effort, stamp in backlog if observe_backlog else ():
                    law.observe(q, q_d, qd_d, qdd_d, tau_applied=effort, stamp_ns=stamp)
                backlog, age = [], 0
                torque = held = law.step(state.q, *sample, tau_applied=state.tau_drive,
                                         stamp_ns=k * MS)
            state = plant.step(torque)
    finally:
        plant.close()
    return errors


@pytest.mark.parametrize("observe_backlog", [True, False], ids=["backlog", "backlog_dropped"])
def test_the_law_recovers_from_20_ms_stops_within_100_ms(observe_backlog: bool) -> None:
    """What test_tde_realtime's starvation asks of the law, without the machine's jitter:
    20 ms without commands every 200 ms (the plant's watchdog then zero torque), from
    1.2 s on the path in motion. From 100 ms after each stop to the next, the error is
    within twice the nominal (the same law, same path, no stop). The backlog of states
    the stop left is what keeps the running sum of eq. 27 right: dropped (the stamps
    still say how long the gap was), the error grows stop after stop."""
    steps, first = 3000, 1197
    stops = [(first + 200 * i, first + 200 * i + 21) for i in range(8)]
    nominal = _starved_episode("tdcfos", [], steps)[500:].max()
    errors = _starved_episode("tdcfos", stops, steps, observe_backlog=observe_backlog)
    ratios = [errors[last + 100:next_first].max() / nominal
              for (_, last), (next_first, _) in zip(stops, [*stops[1:], (steps, 0)],
                                                    strict=True)]
    peaks = [errors[last:last + 30].max() / nominal for _, last in stops]
    if observe_backlog:
        assert min(peaks) > 5.0  # the stops did throw the arms off the path
        assert max(ratios) <= 2.0, np.round(ratios, 2)
    else:
        assert max(ratios) > 2.0
