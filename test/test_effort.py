"""Matched-effort study (delta_experiment.effort): search helpers and a short run."""

from __future__ import annotations

import math

import pytest

from delta_experiment.effort import (
    EffortConfigError,
    EffortSettings,
    bisect_boundary,
    format_effort,
    match_by_secant,
    pareto_front,
    run_effort_study,
    write_effort,
)


def test_pareto_front_keeps_only_points_nothing_beats() -> None:
    points = [(1.0, 5.0), (2.0, 3.0), (2.5, 4.0), (3.0, 1.0), (4.0, 1.0), (0.5, 9.0)]
    assert pareto_front(points) == [5, 0, 1, 3]


def test_secant_match_reaches_the_target_within_tolerance() -> None:
    calls: list[float] = []

    def tv(k_d: float) -> float:
        calls.append(k_d)
        return 0.3 * k_d**0.8 + 40.0

    x, value, count = match_by_secant(tv, 330.0, 1000.0, 3000.0, 0.05)
    assert abs(value / 330.0 - 1.0) <= 0.05 and count == len(calls) <= 8
    assert value == tv(x)


def test_bisection_brackets_the_boundary() -> None:
    low, high = bisect_boundary(lambda m: m < 11.3, 1.0, 64.0, 8)
    assert low < 11.3 <= high and high / low < 1.1
    assert bisect_boundary(lambda m: True, 1.0, 64.0, 4) == (64.0, math.inf)
    assert bisect_boundary(lambda m: False, 1.0, 64.0, 4) == (0.0, 1.0)


def test_settings_name_the_bad_key() -> None:
    settings = EffortSettings.from_config()
    assert any(math.isclose(k, 1800.474) for k in settings.k_d)
    for key, value in (("k_d", []), ("lambda_order", [0.1, 1.5]), ("seeds", 1),
                       ("match_tolerance", 0.7)):
        with pytest.raises(EffortConfigError, match=f"effort.{key}"):
            EffortSettings.from_config(**{key: value})


@pytest.mark.nodes
@pytest.mark.slow
def test_short_study_writes_tables_and_figures(tmp_path) -> None:
    settings = EffortSettings.from_config(k_d=[900.0, 3600.0], lambda_order=[0.2], seeds=2,
                                          max_steps=250)
    study = run_effort_study(["scenario1"], settings)
    result = study.scenarios[0]
    assert result.reference.label == "tdcfos" and len(result.reference.runs) == 2
    assert result.matched.label == "tdcios"
    text = format_effort(study)
    assert "matched TV" in text and "| tdcfos | Table 2 | 1800 |" in text
    written = write_effort(study, tmp_path)
    assert (tmp_path / "pareto_scenario1.png").stat().st_size > 10_000
    assert {p.name for p in written} >= {"effort.json", "effort.md"}
