"""The headless experiment: plant and control law in one process (issue 3)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from delta_common.config import load_robot
from delta_experiment.cli import main
from delta_experiment.headless import run_episode


@pytest.fixture(scope="module")
def short_runs() -> dict[str, object]:
    return {law: run_episode(law, "scenario1", max_steps=900) for law in ("tdcfos", "tdcios")}


def test_episode_is_step_aligned_and_finite(short_runs: dict[str, object]) -> None:
    record = short_runs["tdcfos"]
    assert record.q.shape == record.q_d.shape == record.tau.shape == (900, 3)
    assert np.all(np.diff(record.t) > 0)
    assert record.t[1] == pytest.approx(1e-3)
    assert np.all(np.isfinite(record.tau))
    assert record.fault == ""
    # The run starts on the reference at rest: the first error is within an encoder step.
    assert np.abs(record.q_d[0] - record.q[0]).max() < 2 * 2 * np.pi / (4096 * 12)


def test_controller_sees_quantised_positions(short_runs: dict[str, object]) -> None:
    record = short_runs["tdcios"]
    quantum = 2 * np.pi / (4096 * 12)
    counts = (record.q - record.q[0]) / quantum
    assert np.allclose(counts, np.round(counts), atol=1e-6)
    assert np.abs(record.q - record.q_true).max() <= quantum


def test_tracking_errors_are_small_and_tdcfos_beats_tdcios(short_runs: dict[str, object]) -> None:
    fos, ios = short_runs["tdcfos"].metrics, short_runs["tdcios"].metrics
    assert fos.rmse_norm < 0.01 and ios.rmse_norm < 0.01
    assert fos.rmse_norm < ios.rmse_norm


def test_same_seed_same_run_other_seed_other_run() -> None:
    """With encoder noise on (robot.yaml has none), the seed decides the noise: the same
    seed gives the same run bit for bit, another seed another run."""
    robot = load_robot()
    robot["encoder"]["noise_std_counts"] = 0.5
    a, b, c = (run_episode("tdcfos", "scenario2", robot_cfg=robot, max_steps=300, seed=seed)
               for seed in (3, 3, 4))
    assert np.array_equal(a.q, b.q) and np.array_equal(a.tau, b.tau)
    assert not np.array_equal(a.q, c.q) and not np.array_equal(a.tau, c.tau)


@pytest.mark.nodes  # the seeded statistics run in worker processes
def test_cli_headless_writes_tables_json_csv(tmp_path, capsys) -> None:
    code = main(["--headless", "--scenarios", "scenario1", "--laws", "tdcfos", "tdcios",
                 "--max-steps", "400", "--out", str(tmp_path)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "Scenario 1 (Table 3)" in printed and "TDCFOS (paper, as rad)" in printed
    assert "TDCIOS (paper, as deg → rad)" in printed
    run_dir = next(tmp_path.iterdir())
    payload = json.loads((run_dir / "results.json").read_text())
    assert set(payload["results"]["scenario1"]) == {"tdcfos", "tdcios"}
    assert len(payload["results"]["scenario1"]["tdcfos"]["rmse"]) == 3
    assert (run_dir / "results.csv").read_text().count("\n") == 1 + 4 + 4
    assert (run_dir / "tables.md").is_file()
