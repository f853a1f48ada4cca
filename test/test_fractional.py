"""Grünwald-Letnikov operators (paper eqs. 24-25): weights, closed forms, streaming = batch."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import binom, gamma

from delta_control.fractional import (
    FractionalOperatorError,
    StreamingGL,
    gl_batch,
    gl_coefficients,
)

CLOSED_FORM_ORDERS = (0.1, 0.5, 0.9, 1.1, 1.5, -0.5)


@pytest.mark.parametrize("order", [*CLOSED_FORM_ORDERS, 0.0, 1.0, 2.0, -1.0, 3.7])
def test_coefficients_follow_recursion_and_binomial(order: float) -> None:
    c = gl_coefficients(order, 40)
    assert c.shape == (40,)
    assert c[0] == 1.0
    for j in range(1, 40):
        assert c[j] == pytest.approx((1.0 - (1.0 + order) / j) * c[j - 1], rel=1e-14, abs=0)
    # (-1)^j binom(order, j) = (-1)^j order (order-1) ... (order-j+1) / j!  (eq. 24)
    expected = [
        (-1) ** j * math.prod(order - i for i in range(j)) / math.factorial(j) for j in range(40)
    ]
    np.testing.assert_allclose(c, expected, rtol=1e-10, atol=1e-14)
    if order != round(order):
        np.testing.assert_allclose(
            c, (-1.0) ** np.arange(40) * binom(order, np.arange(40)), rtol=1e-10
        )


def test_integer_orders_give_difference_stencils() -> None:
    np.testing.assert_array_equal(gl_coefficients(0.0, 5), [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(gl_coefficients(1.0, 5), [1, -1, 0, 0, 0])
    np.testing.assert_array_equal(gl_coefficients(2.0, 5), [1, -2, 1, 0, 0])
    np.testing.assert_array_equal(gl_coefficients(0.5, 1), [1.0])


@pytest.mark.parametrize(
    ("order", "n"),
    [(math.nan, 3), (math.inf, 3), ("half", 3), (0.5, 0), (0.5, -2), (0.5, 2.5), (0.5, True)],
)
def test_bad_coefficient_arguments_raise(order: object, n: object) -> None:
    with pytest.raises(FractionalOperatorError):
        gl_coefficients(order, n)  # type: ignore[arg-type]


def _closed_form(order: float, power: int, t: np.ndarray) -> np.ndarray:
    """D^a t^k = Γ(k+1)/Γ(k+1-a) t^(k-a) (Riemann-Liouville, lower terminal 0)."""
    return gamma(power + 1) / gamma(power + 1 - order) * t ** (power - order)


@pytest.mark.parametrize("order", CLOSED_FORM_ORDERS)
@pytest.mark.parametrize("power", [1, 2])
def test_streaming_matches_closed_form_and_converges_first_order(order: float, power: int) -> None:
    errors = []
    for h in (1e-3, 5e-4):
        t = np.arange(round(1.0 / h) + 1) * h
        signal = np.stack([t**power, 2.0 * t**power, -(t**power)], axis=1)
        operator = StreamingGL(order, memory=len(t), period=h)  # full memory
        result = np.array([operator.push(sample)[0].copy() for sample in signal])
        late = t >= 0.5
        exact = _closed_form(order, power, t[late])[:, None] * np.array([1.0, 2.0, -1.0])
        relative = np.max(np.abs(result[late] - exact) / np.abs(exact))
        errors.append(relative)
    assert errors[0] < 3e-3, f"relative error {errors[0]:.2e} at h = 1 ms"
    # GL is first-order accurate: halving h roughly halves the error.
    assert 1.6 < errors[0] / errors[1] < 2.4


def test_order_one_is_backward_difference_and_order_zero_identity() -> None:
    rng = np.random.default_rng(1)
    signal = rng.normal(size=(200, 3))
    h = 1e-3
    operator = StreamingGL((1.0, 0.0), memory=5, period=h)
    out = np.array([operator.push(x).copy() for x in signal])
    np.testing.assert_allclose(out[1:, 0], np.diff(signal, axis=0) / h, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(out[0, 0], signal[0] / h)  # zero before the first sample
    np.testing.assert_array_equal(out[:, 1], signal)


@pytest.mark.parametrize("memory", [1, 7, 64, 1000])
def test_streaming_equals_batch_formula_for_several_orders(memory: int) -> None:
    rng = np.random.default_rng(memory)
    signal = np.cumsum(rng.normal(size=(600, 3)), axis=0)
    h = 1e-3
    orders = (0.9, 1.1, -0.5, 0.1)
    operator = StreamingGL(orders, memory=memory, period=h, channels=3)
    streamed = np.array([operator.push(x).copy() for x in signal])  # (n, orders, 3)
    for index, order in enumerate(orders):
        batch = gl_batch(signal, order, h, memory=memory)
        np.testing.assert_allclose(streamed[:, index], batch, rtol=1e-11, atol=1e-9)


def test_full_memory_batch_equals_direct_sum() -> None:
    rng = np.random.default_rng(3)
    signal = rng.normal(size=30)
    h, order = 0.01, 0.7
    c = gl_coefficients(order, 30)
    direct = [h**-order * sum(c[j] * signal[k - j] for j in range(k + 1)) for k in range(30)]
    np.testing.assert_allclose(gl_batch(signal, order, h), direct, rtol=1e-12)


def test_reset_with_fill_models_a_signal_at_rest() -> None:
    h, x0 = 1e-3, np.array([0.2, -0.4, 1.0])
    operator = StreamingGL((1.0, 0.9, 0.0), memory=100, period=h)
    operator.reset(x0)
    out = operator.push(x0)
    np.testing.assert_allclose(out[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(out[1], h**-0.9 * gl_coefficients(0.9, 101).sum() * x0)
    np.testing.assert_array_equal(out[2], x0)
    operator.reset()
    np.testing.assert_allclose(operator.push(x0)[0], x0 / h)


def test_push_difference_stores_the_difference() -> None:
    operator = StreamingGL(1.0, memory=3, period=0.5)
    a, b = np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.5, 0.5])
    stored = operator.push_difference(a, b)
    np.testing.assert_array_equal(stored, a - b)
    np.testing.assert_array_equal(operator.latest()[0], (a - b) / 0.5)


def test_result_view_is_read_only() -> None:
    operator = StreamingGL(0.5, memory=4, period=1e-3)
    out = operator.push(np.ones(3))
    with pytest.raises(ValueError):
        out[0, 0] = 1.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"orders": 0.5, "memory": 0, "period": 1e-3},
        {"orders": 0.5, "memory": 2.0, "period": 1e-3},
        {"orders": math.nan, "memory": 5, "period": 1e-3},
        {"orders": [], "memory": 5, "period": 1e-3},
        {"orders": 0.5, "memory": 5, "period": 0.0},
        {"orders": 0.5, "memory": 5, "period": math.nan},
        {"orders": 0.5, "memory": 5, "period": 1e-3, "channels": 0},
    ],
)
def test_bad_operator_arguments_raise(kwargs: dict) -> None:
    with pytest.raises(FractionalOperatorError):
        StreamingGL(**kwargs)


def test_bad_samples_raise() -> None:
    operator = StreamingGL(0.5, memory=4, period=1e-3)
    with pytest.raises(FractionalOperatorError, match="shape"):
        operator.push(np.ones(4))
    with pytest.raises(FractionalOperatorError):
        operator.reset(np.array([1.0, math.nan, 0.0]))
    with pytest.raises(FractionalOperatorError):
        gl_batch(np.array([1.0, math.nan]), 0.5, 1e-3)
    with pytest.raises(FractionalOperatorError):
        gl_batch(np.ones((2, 2, 2)), 0.5, 1e-3)
