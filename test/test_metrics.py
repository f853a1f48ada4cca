"""Tracking metrics as the paper reports them (Tables 3-4, abstract) and a chattering measure."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from delta_control.metrics import (
    MetricsError,
    TrackingMetrics,
    chattering_total_variation,
    reduction_percent,
    tracking_metrics,
)

# Table 3 (scenario 1) and Table 4 (scenario 2), joints 1..3; TDCIOS MAE joint 1 printed as
# 0.012 (impossible below its RMSE, READING-NOTES.md): it is never the maximum either way.
TABLES = {
    1: {
        "tdcfos": ([0.0143, 0.0158, 0.01], [0.058, 0.097, 0.07]),
        "tdcios": ([0.0295, 0.0271, 0.0241], [0.012, 0.12, 0.158]),
    },
    2: {
        "tdcfos": ([0.011, 0.01, 0.007], [0.117, 0.079, 0.137]),
        "tdcios": ([0.017, 0.032, 0.015], [0.1643, 0.2063, 0.2523]),
    },
}


def _table(scenario: int, law: str) -> TrackingMetrics:
    return TrackingMetrics.from_joint_values(*TABLES[scenario][law])


def test_table_3_gives_the_abstract_figures() -> None:
    fos, ios = _table(1, "tdcfos"), _table(1, "tdcios")
    assert round(fos.rmse_norm, 4) == 0.0235
    assert fos.mae_max == 0.097
    assert round(reduction_percent(ios.rmse_norm, fos.rmse_norm), 1) == 49.6
    assert round(reduction_percent(ios.mae_max, fos.mae_max), 1) == 38.6


def test_table_4_aggregates_as_in_reading_notes() -> None:
    fos, ios = _table(2, "tdcfos"), _table(2, "tdcios")
    assert round(reduction_percent(ios.mae_max, fos.mae_max), 1) == 45.7
    assert round(reduction_percent(ios.rmse_norm, fos.rmse_norm), 1) == 58.1
    per_joint = reduction_percent(ios.rmse, fos.rmse)
    assert per_joint.shape == (3,)
    assert round(float(np.mean(per_joint)), 1) == 52.5


def test_tracking_metrics_of_known_errors() -> None:
    t = np.linspace(0.0, 1.0, 100_001)
    q_d = np.zeros((t.size, 3))
    q = np.stack([0.02 * np.sin(2 * np.pi * 5 * t), np.full(t.size, -0.01), 0 * t], axis=1)
    m = tracking_metrics(q_d, q)
    np.testing.assert_allclose(m.rmse, [0.02 / math.sqrt(2), 0.01, 0.0], rtol=1e-4)
    np.testing.assert_allclose(m.mae, [0.02, 0.01, 0.0], rtol=1e-6)
    assert m.rmse_norm == pytest.approx(math.hypot(0.02 / math.sqrt(2), 0.01), rel=1e-4)
    assert m.mae_max == pytest.approx(0.02, rel=1e-6)
    assert m.as_dict()["mae"][1] == pytest.approx(0.01)


def test_reduction_percent_scalars_and_arrays() -> None:
    assert reduction_percent(2.0, 1.0) == 50.0
    assert reduction_percent(1.0, 1.5) == -50.0
    np.testing.assert_allclose(reduction_percent([1.0, 4.0], [0.5, 1.0]), [50.0, 75.0])
    assert isinstance(reduction_percent(2.0, 1.0), float)


def test_chattering_total_variation() -> None:
    h = 1e-3
    square = np.tile([[0.1, 0.0, 2.0], [-0.1, 0.0, 2.0]], (500, 1))  # switches every sample
    np.testing.assert_allclose(chattering_total_variation(square, h), [200.0, 0.0, 0.0])
    ramp = np.linspace(0.0, 3.0, 1001)[:, None] * np.ones(3)  # 3 N·m over 1 s
    np.testing.assert_allclose(chattering_total_variation(ramp, h), 3.0)


@pytest.mark.parametrize(
    "call",
    [
        lambda: tracking_metrics(np.zeros((5, 3)), np.zeros((4, 3))),
        lambda: tracking_metrics(np.zeros((0, 3)), np.zeros((0, 3))),
        lambda: tracking_metrics(np.full((5, 3), math.nan), np.zeros((5, 3))),
        lambda: tracking_metrics(np.zeros((5, 3, 2)), np.zeros((5, 3, 2))),
        lambda: reduction_percent(0.0, 1.0),
        lambda: reduction_percent(1.0, math.nan),
        lambda: reduction_percent([1.0, 2.0], [1.0, 2.0, 3.0]),
        lambda: TrackingMetrics.from_joint_values([0.1, 0.2], [0.1]),
        lambda: TrackingMetrics.from_joint_values([-0.1], [0.1]),
        lambda: chattering_total_variation(np.zeros((1, 3)), 1e-3),
        lambda: chattering_total_variation(np.zeros((5, 3)), 0.0),
    ],
)
def test_bad_inputs_raise_metrics_error(call: Callable[[], object]) -> None:
    with pytest.raises(MetricsError):
        call()
