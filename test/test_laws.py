"""TDE (eq. 5) and the three laws (eqs. 8, 26-29) on a test plant the controllers do not know."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from delta_common.config import config_path
from delta_control.fractional import gl_batch
from delta_control.laws import (
    DIAGNOSTIC_NAMES,
    LAW_NAMES,
    ControllerInputError,
    ControllerParameterError,
    ControllerParams,
    make_law,
)

H = 1e-3
ENCODER_STEP = 2.0 * math.pi / (4096 * 12)  # rad per count at the joint (motor encoder, 12:1)
Q0 = np.array([1.0, 1.2, 0.9])


class JointPlant:
    """Three independent joints: configuration-dependent inertia (~0.013 kg m^2), gravity,
    Coulomb + viscous friction, quantised encoder. Torque held over each 1 ms sample and
    integrated with 10 semi-implicit Euler sub-steps. Unknown to the controller."""

    def __init__(self, q0: np.ndarray, inertia: float = 0.013) -> None:
        self.q = np.array(q0, dtype=float)
        self.v = np.zeros(3)
        self.inertia = inertia

    def acceleration(self, tau: np.ndarray) -> np.ndarray:
        inertia = self.inertia * (1.0 + 0.15 * np.cos(self.q))
        gravity = 0.25 * np.cos(self.q)
        friction = 0.05 * np.tanh(self.v / 0.005) + 0.01 * self.v
        return (tau - gravity - friction) / inertia

    def advance(self, tau: np.ndarray) -> None:
        dt = H / 10
        for _ in range(10):
            self.v = self.v + dt * self.acceleration(tau)
            self.q = self.q + dt * self.v

    def measure(self) -> np.ndarray:
        return np.round(self.q / ENCODER_STEP) * ENCODER_STEP


def reference(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth 1 Hz swing starting at rest (zero velocity and acceleration at t = 0)."""
    amplitude = np.array([0.3, -0.2, 0.25])
    w = 2.0 * math.pi
    c, s = math.cos(w * t), math.sin(w * t)
    q = Q0 + amplitude * (1.0 - c) ** 2 / 4.0
    qd = amplitude * (1.0 - c) * s * w / 2.0
    qdd = amplitude * w * w * (s * s + (1.0 - c) * c) / 2.0
    return q, qd, qdd


def closed_loop(name: str, params: ControllerParams, seconds: float = 2.0) -> dict:
    law = make_law(name, params)
    plant = JointPlant(Q0)
    law.reset(plant.measure())
    n = round(seconds / H)
    log = {key: np.zeros((n, 3)) for key in ("e", "tau", "tde_error")}
    for k in range(n):
        q_d, qd_d, qdd_d = reference(k * H)
        tau = law.step(plant.measure(), q_d, qd_d, qdd_d)
        # TDE error H_t = N̂_t - N_t, with N_t = q̈_t - M̄⁻¹ τ_t (eqs. 3, 9) from the plant.
        true_n = plant.acceleration(tau) - tau / params.m_bar
        log["tde_error"][k] = law.diagnostics[3:6] - true_n
        plant.advance(tau)
        log["e"][k] = q_d - plant.q
        log["tau"][k] = tau
    return log


@pytest.fixture(scope="module")
def params() -> ControllerParams:
    return ControllerParams.from_ros_params_file()


@pytest.fixture(scope="module", params=LAW_NAMES)
def run(request: pytest.FixtureRequest, params: ControllerParams) -> tuple[str, dict]:
    return request.param, closed_loop(request.param, params)


# --- parameters -------------------------------------------------------------------------


def test_defaults_are_table_2_and_come_from_the_ros_params_file(params: ControllerParams) -> None:
    data = yaml.safe_load(config_path("controller").read_text())
    ros = data["delta_controller"]["ros__parameters"]
    # torque_limit alone is derived (robot.yaml's drive limit, test_tde_applied.py).
    assert set(ControllerParams.FIELD_NAMES) - {"torque_limit"} <= set(ros)
    np.testing.assert_array_equal(params.k_d, [1800.474] * 3)
    np.testing.assert_array_equal(params.k_p, [5.461] * 3)
    np.testing.assert_array_equal(params.m_bar, [0.001] * 3)
    assert params.lambda_order == 0.1
    assert params.sampling_period == H
    from_file = {key: ros[key] for key in ControllerParams.FIELD_NAMES if key in ros}
    assert {k: v for k, v in params.to_ros_parameters().items() if k in ros} == from_file
    defaults = ControllerParams()
    np.testing.assert_array_equal(defaults.tdc_k_p, params.tdc_k_p)
    assert defaults.gl_memory == params.gl_memory


def test_ros_params_file_types_are_ros_compatible() -> None:
    ros = yaml.safe_load(config_path("controller").read_text())["delta_controller"][
        "ros__parameters"
    ]
    for key, value in ros.items():
        if isinstance(value, list):
            assert len({type(x) for x in value}) == 1, f"{key}: mixed types in an array"
        else:
            assert isinstance(value, (str, int, float, bool)), key


def test_partial_params_file_and_kwargs_fill_from_defaults(tmp_path: Path) -> None:
    path = tmp_path / "mine.yaml"
    path.write_text(
        "delta_controller:\n  ros__parameters:\n    k_p: [1.0, 2.0, 3.0]\n"
        "    use_sim_time: true\n    qos_depth: 10\n"
    )
    mine = ControllerParams.from_ros_params_file(path)
    np.testing.assert_array_equal(mine.k_p, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(mine.k_d, [1800.474] * 3)
    scalar = ControllerParams(k_d=10.0, law="TDC")
    np.testing.assert_array_equal(scalar.k_d, [10.0] * 3)
    assert scalar.law == "tdc"
    assert scalar.replace(gl_memory=5).gl_memory == 5
    with pytest.raises(ControllerParameterError, match="no ros__parameters"):
        ControllerParams.from_ros_params_file(path, node_name="someone_else")


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("lambda_order", 0.0),
        ("lambda_order", 1.0),
        ("lambda_order", 1.5),
        ("lambda_order", -0.1),
        ("lambda_order", math.nan),
        ("m_bar", 0.0),
        ("m_bar", [0.001, -0.001, 0.001]),
        ("m_bar", math.nan),
        ("m_bar", [0.001, 0.001]),
        ("k_d", 0.0),
        ("k_d", [1.0, math.inf, 1.0]),
        ("k_p", -5.461),
        ("k_p", "big"),
        ("tdc_k_d", 0.0),
        ("tdc_k_p", -1.0),
        ("gl_memory", 0),
        ("gl_memory", 2.5),
        ("gl_memory", True),
        ("sampling_period", 0.0),
        ("sampling_period", math.nan),
        ("law", "pid"),
    ],
)
def test_out_of_range_parameters_raise_naming_the_parameter(name: str, value: object) -> None:
    with pytest.raises(ControllerParameterError, match=f"'{name}'") as caught:
        ControllerParams(**{name: value})
    assert caught.value.parameter == name
    assert isinstance(caught.value, ValueError)


def test_unknown_law_name_lists_the_valid_ones(params: ControllerParams) -> None:
    with pytest.raises(ControllerParameterError, match="tdcfos, tdcios, tdc"):
        make_law("sliding", params)
    assert make_law(" TDCFOS ", params).name == "tdcfos"


# --- first samples, inputs, reset --------------------------------------------------------


@pytest.mark.parametrize("name", LAW_NAMES)
def test_finite_torque_from_the_first_samples(name: str, params: ControllerParams) -> None:
    law = make_law(name, params)
    law.reset(Q0)
    q_d, qd_d, qdd_d = Q0 + 0.01, np.full(3, 0.5), np.full(3, 20.0)  # error at t = 0
    for _ in range(5):
        tau = law.step(Q0.copy(), q_d, qd_d, qdd_d)
        assert tau.shape == (3,) and np.all(np.isfinite(tau))
        assert np.all(np.isfinite(law.diagnostics))
    # without reset: the first measurement arms the law
    fresh = make_law(name, params)
    assert np.all(np.isfinite(fresh.step(Q0.copy(), q_d, qd_d, qdd_d)))


@pytest.mark.parametrize("name", LAW_NAMES)
def test_bad_inputs_raise_and_the_law_rearms(name: str, params: ControllerParams) -> None:
    law = make_law(name, params)
    law.reset(Q0)
    zero = np.zeros(3)
    with pytest.raises(ControllerInputError, match="q_d"):
        law.step(Q0, np.array([1.0, math.nan, 1.0]), zero, zero)
    with pytest.raises(ControllerInputError, match="shape"):
        law.step(Q0, np.zeros(4), zero, zero)
    with pytest.raises(ControllerInputError, match="q0"):
        law.reset([1.0, math.inf, 0.0])
    tau = law.step([1.0, 1.2, 0.9], [1.0, 1.2, 0.9], [0, 0, 0], (0, 0, 0))  # lists are fine
    assert np.all(np.isfinite(tau))


@pytest.mark.parametrize("name", LAW_NAMES)
def test_reset_reproduces_the_same_torques(name: str, params: ControllerParams) -> None:
    law = make_law(name, params.replace(gl_memory=20))
    rng = np.random.default_rng(7)
    inputs = [(Q0 + 1e-3 * rng.normal(size=3), *reference(k * H)) for k in range(60)]
    runs = []
    for _ in range(2):
        law.reset(Q0)
        runs.append(np.array([law.step(*row) for row in inputs]))
    np.testing.assert_array_equal(runs[0], runs[1])


# --- the equations, checked against an independent evaluation ----------------------------


def _record(name: str, params: ControllerParams, steps: int = 300) -> dict:
    """The literal equations (``tde_torque: commanded``: τ_{t-L} is the previous torque,
    nothing clipped); what ``applied`` changes is tested in test_tde_applied.py."""
    law = make_law(name, params.replace(tde_torque="commanded"))
    rng = np.random.default_rng(11)
    q_meas = Q0 + np.cumsum(1e-4 * rng.normal(size=(steps, 3)), axis=0)
    refs = [reference(k * H) for k in range(steps)]
    law.reset(q_meas[0])
    tau, diag = [], []
    for k in range(steps):
        tau.append(law.step(q_meas[k], *refs[k]))
        diag.append(law.diagnostics.copy())
    q_d, qd_d, qdd_d = (np.array([r[i] for r in refs]) for i in range(3))
    return {
        "q": q_meas,
        "q_d": q_d,
        "qd_d": qd_d,
        "qdd_d": qdd_d,
        "tau": np.array(tau),
        "s": np.array(diag)[:, 0:3],
        "n_hat": np.array(diag)[:, 3:6],
        "u": np.array(diag)[:, 6:9],
    }


def _history(x: np.ndarray, first: np.ndarray, before: int) -> np.ndarray:
    return np.vstack([np.repeat(first[None], before, axis=0), x])


def test_tde_and_torque_follow_eqs_5_and_27(params: ControllerParams) -> None:
    r = _record("tdcios", params)
    q = _history(r["q"], r["q"][0], 2)  # at rest at q0 before the start
    qdd_delayed = (q[2:] - 2 * q[1:-1] + q[:-2]) / H**2  # central difference at t - h
    tau_delayed = np.vstack([np.zeros(3), r["tau"][:-1]])
    np.testing.assert_allclose(
        r["n_hat"], qdd_delayed - tau_delayed / params.m_bar, rtol=1e-9, atol=1e-6
    )
    expected_tau = tau_delayed - params.m_bar * qdd_delayed + params.m_bar * r["u"]  # eq. 27
    np.testing.assert_allclose(r["tau"], expected_tau, rtol=1e-9, atol=1e-12)


def test_tdcfos_follows_eqs_26_28(params: ControllerParams) -> None:
    memory = 50
    p = params.replace(gl_memory=memory)
    r = _record("tdcfos", p)
    e = r["q_d"] - r["q"]
    lam = p.lambda_order
    padded = _history(e, e[0], memory)  # constant error history before the start
    d_surface = gl_batch(padded, 1 - lam, H, memory)[memory:]
    d_law = gl_batch(padded, 1 + lam, H, memory)[memory:]
    s = p.k_d * e + d_surface
    np.testing.assert_allclose(r["s"], s, rtol=1e-9, atol=1e-9)
    u = r["qdd_d"] + p.k_d * d_law + p.k_p * np.sign(s)
    np.testing.assert_allclose(r["u"], u, rtol=1e-9, atol=1e-6)


@pytest.mark.parametrize("source", ["sampled_error", "reference_velocity"])
@pytest.mark.parametrize("name", ["tdcios", "tdc"])
def test_integer_order_laws_follow_eqs_29_and_8_corrected(
    name: str, source: str, params: ControllerParams
) -> None:
    p = params.replace(edot_source=source)
    r = _record(name, p)
    e = r["q_d"] - r["q"]
    if source == "sampled_error":
        edot = np.diff(_history(e, e[0], 1), axis=0) / H  # backward difference of e
    else:
        qd = np.diff(_history(r["q"], r["q"][0], 1), axis=0) / H  # backward difference
        edot = r["qd_d"] - qd
    if name == "tdcios":
        s = edot + p.k_d * e
        u = r["qdd_d"] + p.k_d * edot + p.k_p * np.sign(s)
    else:
        s = e  # TDC has no surface; the slot carries e
        u = r["qdd_d"] + p.tdc_k_d * edot + p.tdc_k_p * e
    np.testing.assert_allclose(r["s"], s, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(r["u"], u, rtol=1e-9, atol=1e-6)


def test_edot_source_default_and_choices(params: ControllerParams) -> None:
    assert ControllerParams().edot_source == "sampled_error"
    assert params.replace(edot_source=" Reference_Velocity ").edot_source == (
        "reference_velocity"
    )
    with pytest.raises(ControllerParameterError, match="edot_source"):
        params.replace(edot_source="analytic")


def _synthetic_inputs(steps: int = 3000) -> list[tuple[np.ndarray, ...]]:
    """A 1 Hz reference per joint and a lagging, quantised measurement of it."""
    t = np.arange(steps)[:, None] * H
    phase = np.array([0.0, 2.0, 4.0])
    w = 2.0 * np.pi
    resolution = 2.0 * np.pi / 49152.0
    q_meas = np.round((1.0 + 0.2 * np.sin(w * (t - 0.002) + phase)) / resolution) * resolution
    q_d = 1.0 + 0.2 * np.sin(w * t + phase)
    qd_d = 0.2 * w * np.cos(w * t + phase)
    qdd_d = -0.2 * w**2 * np.sin(w * t + phase)
    return [(q_meas[k], q_d[k], qd_d[k], qdd_d[k]) for k in range(steps)]


def test_tdcios_is_the_lambda_to_zero_limit_of_tdcfos(params: ControllerParams) -> None:
    """Eqs. 26-28 at λ -> 0 are eq. 29 (corrected) when ė is GL order 1 of the sampled e.

    Relative agreement of the torque sequences, 1e-5 of their largest magnitude; with
    ``reference_velocity`` the two laws differ by far more (the half-sample lag of q̇).
    """
    inputs = _synthetic_inputs()
    limit = make_law("tdcfos", params.replace(lambda_order=1e-6))
    limit.reset(inputs[0][0])
    tau_limit = np.array([limit.step(*row) for row in inputs])
    scale = np.abs(tau_limit).max()
    gaps = {}
    for source in ("sampled_error", "reference_velocity"):
        law = make_law("tdcios", params.replace(edot_source=source))
        law.reset(inputs[0][0])
        tau = np.array([law.step(*row) for row in inputs])
        gaps[source] = np.abs(tau - tau_limit).max() / scale
    assert gaps["sampled_error"] < 1e-5, gaps
    assert gaps["reference_velocity"] > 1e-2, gaps


def test_diagnostics_layout_and_read_only(params: ControllerParams) -> None:
    law = make_law("tdcfos", params)
    law.step(Q0, *reference(0.1))
    assert DIAGNOSTIC_NAMES == (
        "s_1", "s_2", "s_3", "n_hat_1", "n_hat_2", "n_hat_3", "u_1", "u_2", "u_3",
    )  # fmt: skip
    named = law.diagnostics_named()
    np.testing.assert_array_equal(np.concatenate(named), law.diagnostics)
    with pytest.raises(ValueError):
        law.diagnostics[0] = 1.0


# --- closed loop on the unknown plant ----------------------------------------------------


def test_each_law_tracks_a_smooth_reference(run: tuple[str, dict]) -> None:
    name, log = run
    assert np.all(np.isfinite(log["tau"]))
    rmse = np.sqrt(np.mean(log["e"] ** 2, axis=0))
    peak = np.max(np.abs(log["e"]), axis=0)
    # reference swings 0.2-0.3 rad; encoder step 1.3e-4 rad
    assert np.all(rmse < 2e-3), f"{name}: RMSE {rmse}"
    assert np.all(peak < 4e-3), f"{name}: max |e| {peak}"


def test_tde_error_stays_bounded(run: tuple[str, dict]) -> None:
    name, log = run
    error = np.abs(log["tde_error"][5:])
    half = len(error) // 2
    assert np.max(error) < 3000.0, f"{name}: max |H| {np.max(error):.0f} rad/s^2"
    assert np.max(error[half:]) < 2.0 * np.max(error[:half]) + 1.0, f"{name}: |H| grows"


def test_table_2_gains_need_a_small_m_bar_over_m_ratio(params: ControllerParams) -> None:
    """k_d = 1800 at 1 kHz: M̄ = 0.001 is stable on M ~ 0.013 (above), M̄ = 0.005 (still
    inside the TDE condition 0 < M̄ < 2M) diverges; it ends in a clear error or a huge
    error, never in NaN torques handed out."""
    with np.errstate(all="ignore"):
        try:
            # The loop itself (no drive limit: the law's clip would bound the oscillation).
            log = closed_loop("tdcfos", params.replace(m_bar=0.005, tde_torque="commanded"),
                              seconds=1.0)
        except ControllerInputError:
            return
    assert np.all(np.isfinite(log["tau"]))
    assert np.max(np.abs(log["e"])) > 1.0


def test_non_finite_torque_raises(params: ControllerParams) -> None:
    law = make_law("tdcios", params)
    law.reset(Q0)
    with np.errstate(all="ignore"), pytest.raises(ControllerInputError, match="non-finite"):
        law.step(Q0, Q0, np.zeros(3), np.full(3, 1e308))


def test_benchmark_step_reports_microseconds() -> None:
    from delta_bench.law_step import benchmark_step

    value = benchmark_step("tdcfos", memory=10, steps=50, repeats=1)
    assert math.isfinite(value) and value > 0.0
