"""Seeded statistics and bootstrap intervals (delta_experiment.statistics)."""

from __future__ import annotations

import numpy as np
import pytest

from delta_experiment.statistics import (
    EpisodeTask,
    StatisticsConfigError,
    StatisticsSettings,
    bootstrap_mean,
    bootstrap_reduction,
    decomposition_intervals,
    initial_offset,
    run_tasks,
)


def test_settings_come_from_config_and_bad_values_name_the_key() -> None:
    settings = StatisticsSettings.from_config()
    assert settings.seeds >= 10 and settings.confidence == 0.95
    assert settings.noise_std_counts > 0 and settings.initial_offset_std > 0
    assert StatisticsSettings.from_config(seeds=3).seeds == 3
    for key, value in (("seeds", 1), ("seeds", 2.5), ("confidence", 1.5),
                       ("noise_std_counts", -1.0), ("workers", "two")):
        with pytest.raises(StatisticsConfigError, match=f"statistics.{key}"):
            StatisticsSettings.from_config(**{key: value})


def test_bootstrap_mean_interval_covers_the_mean_and_shrinks_with_samples() -> None:
    rng = np.random.default_rng(1)
    small = bootstrap_mean(rng.normal(10.0, 1.0, 10))
    large = bootstrap_mean(rng.normal(10.0, 1.0, 1000))
    assert small.low < small.estimate < small.high
    assert large.low < 10.0 < large.high
    assert (large.high - large.low) < (small.high - small.low) / 5


def test_reduction_significance_follows_the_data() -> None:
    rng = np.random.default_rng(2)
    base = rng.normal(1.0, 0.05, 12)
    better = base * 0.8 + rng.normal(0.0, 0.01, 12)
    same = rng.normal(1.0, 0.05, 12)
    clear = bootstrap_reduction(base, better)
    assert clear.significant and 15.0 < clear.estimate < 25.0
    assert "not significant" not in clear.format_percent()
    unclear = bootstrap_reduction(base, same)
    assert not unclear.significant and unclear.format_percent().endswith("(not significant)")
    with pytest.raises(ValueError):
        bootstrap_reduction(base, base[:5])


def test_decomposition_shares_add_up_to_the_total() -> None:
    rng = np.random.default_rng(3)
    total_baseline = rng.normal(4.5, 0.1, 10)
    intermediate = rng.normal(1.8, 0.1, 10)
    candidate = rng.normal(1.5, 0.1, 10)
    parts = decomposition_intervals(total_baseline, intermediate, candidate)
    assert parts["estimator"].estimate + parts["fractional"].estimate == pytest.approx(
        parts["total"].estimate)
    direct = bootstrap_reduction(total_baseline, candidate)
    assert parts["total"].estimate == pytest.approx(direct.estimate)


def test_initial_offset_is_per_seed_and_off_at_zero_std() -> None:
    a, b = initial_offset(4, 1e-4), initial_offset(4, 1e-4)
    assert np.array_equal(a, b) and not np.array_equal(a, initial_offset(5, 1e-4))
    assert np.all(np.abs(a) < 1e-3)
    assert np.array_equal(initial_offset(4, 0.0), np.zeros(3))


def test_a_seed_changes_the_run_and_repeats_bit_for_bit() -> None:
    task = EpisodeTask("tdcfos", "scenario1", 3, noise_std_counts=0.25,
                       initial_offset_std=5e-5)
    a, b, c = run_tasks([task, task, EpisodeTask("tdcfos", "scenario1", 4, 0.25, 5e-5)],
                        workers=1)
    assert a.rmse_norm == b.rmse_norm and a.torque_variation == b.torque_variation
    assert a.rmse_norm != c.rmse_norm


@pytest.mark.nodes
@pytest.mark.slow
def test_tdcios_equals_the_lambda_to_zero_limit_of_tdcfos_on_the_plant() -> None:
    """Issue 12: with ``edot_source = sampled_error`` (the default) TDCIOS is TDCFOS at
    λ → 0 on the plant: mean RMSE norm over the seeds within 1 % in both scenarios.

    Single runs are chaotic (docs/control.md, "Statistics"): the means over the seeds of
    config/experiment.yaml are compared. The literal eq. 7 (``reference_velocity``) must
    miss by far, or the test could not tell the discretisations apart.
    """
    settings = StatisticsSettings.from_config()
    def tasks(scenario: str, label: str, **controller: float) -> list[EpisodeTask]:
        return [EpisodeTask(label, scenario, seed, settings.noise_std_counts,
                            settings.initial_offset_std, controller)
                for seed in settings.seed_values]

    n = settings.seeds
    for scenario in ("scenario1", "scenario2"):
        runs = run_tasks(tasks(scenario, "tdcfos", lambda_order=1e-6)
                         + tasks(scenario, "tdcios") + tasks(scenario, "tdcios_rv"),
                         workers=settings.worker_count())
        limit, sampled, literal = (np.mean([o.rmse_norm for o in runs[i * n:(i + 1) * n]])
                                   for i in range(3))
        assert abs(sampled / limit - 1.0) < 0.01, (scenario, limit, sampled)
        assert literal / limit > 1.5, (scenario, limit, literal)
        assert not any(o.fault for o in runs)
