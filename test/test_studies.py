"""Studies beyond the paper (delta_experiment.studies), short runs: columns, verdicts, measures."""

from __future__ import annotations

import dataclasses
import itertools
import math
import re

import numpy as np
import pytest

from delta_control.metrics import MetricsError
from delta_experiment.studies import (
    DIVERGENCE_ERROR_BOUND,
    GL_MEMORY_COLUMNS,
    M_BAR_COLUMNS,
    EpisodeRunner,
    StudyError,
    StudySettings,
    classify,
    format_study,
    gl_memory_study,
    m_bar_study,
    run_studies,
    torque_high_frequency,
    truncated_static_gain,
)


@pytest.fixture(scope="module")
def short_runner() -> EpisodeRunner:
    return EpisodeRunner(max_steps=300, log=None)


def test_gl_memory_study_short_run_has_finite_documented_columns(short_runner):
    settings = StudySettings(gl_memories=(10, 1000), gl_scenarios=("scenario1",),
                             gl_long_rest_s=0.0, benchmark_steps=50, benchmark_repeats=1)
    result = gl_memory_study(short_runner, settings)
    assert result.columns == GL_MEMORY_COLUMNS
    assert [row["gl_memory"] for row in result.rows] == [10, 1000]
    for row in result.rows:
        assert set(GL_MEMORY_COLUMNS) <= set(row)
        for key in ("rmse_norm", "mae_max", "tv_per_s", "us_per_step", "hold_bound"):
            assert math.isfinite(row[key]) and row[key] > 0.0, key
        assert row["verdict"] == "stable"
        assert row["dc_gain"] < 0.0          # truncated D^{1.1}: negative static gain
        assert row["mae_max"] >= row["rmse_norm"] / math.sqrt(3)
    text = format_study(result)
    assert "| scenario | N |" in text and "RMSE norm (rad)" in text and "µs/step" in text
    table = [line for line in text.splitlines() if line.startswith("|")]
    cells = {len(re.split(r"(?<!\\)\|", line)) for line in table}
    assert len(table) == 2 + len(result.rows) and cells == {len(GL_MEMORY_COLUMNS) + 2}


def test_clearly_diverging_m_bar_is_flagged(short_runner):
    settings = StudySettings(m_bars=(0.001, 0.1), m_bar_laws=("tdcios",), m_bar_bisections=0)
    result = m_bar_study(short_runner, settings)
    assert result.columns == M_BAR_COLUMNS
    rows = {row["m_bar"]: row for row in result.rows}
    table2, huge = rows[0.001], rows[0.1]
    assert table2["tde_condition"] and not huge["tde_condition"]
    assert table2["verdict"] == "stable" and table2["verdict_ideal_drive"] == "stable"
    assert table2["rmse_norm"] is not None and table2["rmse_norm"] < 0.01
    # With the drive's clamp the plant is held on the path by a relay limit cycle ...
    assert huge["verdict"] == "saturated" and huge["saturated_share"] > 0.5
    # ... without it the loop runs away and the plant reports a fault.
    assert huge["verdict_ideal_drive"] == "diverged"
    assert "speed" in huge["fault_ideal_drive"] or "limit" in huge["fault_ideal_drive"]
    assert huge["rmse_norm_ideal_drive"] is None


def test_classify_error_bound_and_fault(short_runner):
    summary = short_runner.run("tdcfos", "scenario1")
    assert classify(summary) == "stable"
    far = dataclasses.replace(summary, error_true_max=2 * DIVERGENCE_ERROR_BOUND)
    assert classify(far) == "diverged"
    assert classify(dataclasses.replace(summary, fault="step 9: joint 1 speed")) == "diverged"
    assert classify(dataclasses.replace(summary, saturated_share=0.5)) == "saturated"


def test_torque_high_frequency_share_and_rms_of_two_sines():
    h, n = 1e-3, 2000
    t = np.arange(n) * h
    tau = 0.3 + np.sin(2 * np.pi * 10 * t) + 0.5 * np.sin(2 * np.pi * 200 * t)
    share, rms = torque_high_frequency(np.column_stack([tau, tau]), h, cutoff_hz=50.0)
    np.testing.assert_allclose(share, 0.125 / 0.625, rtol=1e-9)
    np.testing.assert_allclose(rms, 0.5 / math.sqrt(2), rtol=1e-9)
    with pytest.raises(MetricsError):
        torque_high_frequency(tau, h, cutoff_hz=600.0)   # above Nyquist
    with pytest.raises(MetricsError):
        torque_high_frequency(np.full(10, np.nan), h)


def test_truncated_gl_static_gain_vanishes_with_memory():
    gains = [truncated_static_gain(1.1, n, 1e-3) for n in (10, 100, 1000, 10000)]
    assert all(g < 0 for g in gains)
    assert all(abs(b) < abs(a) for a, b in itertools.pairwise(gains))
    assert abs(gains[-1]) < 0.01 * abs(gains[0])


def test_bad_settings_raise_study_error():
    with pytest.raises(StudyError):
        StudySettings(m_bars=())
    with pytest.raises(StudyError):
        StudySettings(m_bars=(0.001, -1.0))
    with pytest.raises(StudyError):
        StudySettings(robustness_cases=("earthquake",))
    with pytest.raises(StudyError):
        run_studies(["no_such_study"], log=None)
    with pytest.raises(StudyError):
        EpisodeRunner(max_steps=2, log=None)
