"""delta_study (issue 15): the grid, one episode per task, the table, resume, both clusters.

The cluster tests start real processes: ``delta_study`` itself, and for the external path
a ``dask scheduler`` and a ``dask worker`` of their own (the way a user scales out), each
in its own process group, ended by SIGTERM then SIGKILL.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from delta_common.robot_config import load_robot_config
from delta_experiment import study
from delta_experiment.study import (
    COLUMNS,
    EFFECTS,
    LAWS,
    Cell,
    Level,
    StudyError,
    StudySettings,
    cells,
    classify,
    read_table,
    run_cell,
    stability_limits,
    t_interval,
)

BIN = Path(sys.executable).parent
ROBOT = load_robot_config()


# ------------------------------------------------------------------------ the grid

def test_full_grid_covers_every_effect_at_four_levels_with_every_law() -> None:
    issue_effects = {"command_delay", "current_loop", "substeps", "gear_stiffness",
                     "backlash", "stribeck", "ripple", "encoder_noise", "encoder_delay",
                     "gl_memory", "m_bar", "payload", "force", "encoder_resolution"}
    assert issue_effects <= set(EFFECTS)
    settings = StudySettings.full()
    assert settings.seeds >= 5 and settings.scenarios == ("scenario1", "scenario2")
    grid = cells(settings, ROBOT)
    for name, effect in EFFECTS.items():
        assert len(effect.levels) >= 4, name
        # One level is today's plant (the backlash sweep runs on a compliant gear: none).
        assert sum(level.baseline for level in effect.levels) == (name != "backlash"), name
    laws = {c.law for c in grid if c.effect == "command_delay"}
    assert laws == set(LAWS) == {"tdcfos", "tdcios", "tdcios_rv", "tdc"}
    assert len({c.key for c in grid}) == len(grid)
    # The baseline level of every effect is one episode per (law, scenario, seed).
    baseline = {c.content for c in grid if c.level.baseline and c.law == "tdc"
                and c.effect != "encoder_noise"}
    assert len(baseline) == 2 * settings.seeds


def test_both_edot_sources_are_in_the_grid() -> None:
    params = {c.law: c.params() for c in cells(StudySettings.quick_grid(
        laws=LAWS), ROBOT)}
    assert params["tdcios"].edot_source == "sampled_error"
    assert params["tdcios_rv"].edot_source == "reference_velocity"


def test_bad_settings_are_refused() -> None:
    for bad in ({"effects": ("earthquake",)}, {"laws": ("pid",)}, {"seeds": 0},
                {"scenarios": ()}, {"max_steps": 2}):
        with pytest.raises(StudyError):
            StudySettings(**bad)


# ------------------------------------------------------------------------ one episode

def _cell(level: Level, law: str = "tdcfos", steps: int = 60, seed: int = 3) -> Cell:
    return Cell("test", level, law, "scenario1", seed, 0.25, 5e-5, steps, ROBOT)


def test_a_cell_is_one_headless_episode_with_its_level() -> None:
    row = run_cell(_cell(Level("1", 1.0, robot={"actuation.command_delay_steps": 1})))
    assert set(COLUMNS) <= set(row)
    assert row["steps"] == 60 and row["verdict"] in ("stable", "saturated", "diverged")
    assert math.isfinite(row["rmse_norm"]) and row["fault"] == ""
    again = run_cell(_cell(Level("1", 1.0, robot={"actuation.command_delay_steps": 1})))
    assert again["rmse_norm"] == row["rmse_norm"]                  # seeded, repeatable
    other = run_cell(_cell(Level("0", 0.0, baseline=True)))
    assert other["rmse_norm"] != row["rmse_norm"]                  # the level acts


def test_a_refused_plant_is_a_diverged_row_not_a_crash() -> None:
    row = run_cell(_cell(Level("stiff", 1e6, robot={"gear.stiffness": 1e6})))
    assert row["verdict"] == "diverged" and "GearStiffnessError" in row["fault"]


def test_classify_and_t_interval() -> None:
    assert classify("", 0.001, 0.0) == "stable"
    assert classify("", 0.001, 0.2) == "saturated"
    assert classify("", 0.2, 0.0) == "diverged"
    assert classify("t=1 s: joint 1 above its upper limit", 0.001, 0.0) == "diverged"
    mean, _, high = t_interval([1.0, 2.0, 3.0])
    assert mean == 2.0 and high - mean == pytest.approx(4.302653 / math.sqrt(3), rel=1e-6)
    assert t_interval([math.nan, 5.0]) == (5.0, 5.0, 5.0)


def _verdict_rows(effect: str, verdicts: dict[str, str]) -> list[dict]:
    return [{"effect": effect, "level": level, "law": "tdcfos", "scenario": scenario,
             "seed": seed, "verdict": verdict, "rmse_norm": 1e-4, "torque_tv": 300.0}
            for level, verdict in verdicts.items() for scenario in ("scenario1", "scenario2")
            for seed in range(3)]


def test_stability_limits_walk_from_the_ideal_end() -> None:
    rows = (_verdict_rows("command_delay", {"0": "stable", "1": "saturated",
                                            "2": "diverged", "3": "diverged"})
            # encoder resolution: the ideal end is the finest (last) level
            + _verdict_rows("encoder_resolution", {"1024": "saturated", "4096": "stable",
                                                   "16384": "stable", "65536": "stable"}))
    limits = {lim["effect"]: lim for lim in stability_limits(rows)}
    assert limits["command_delay"] == {"effect": "command_delay", "law": "tdcfos",
                                       "last_stable": "0", "first_unstable": "1",
                                       "kind": "limit cycle"}
    assert limits["encoder_resolution"]["last_stable"] == "4096"
    assert limits["encoder_resolution"]["first_unstable"] == "1024"


# ------------------------------------------------------------------------ on clusters

def _quick_cells() -> set[tuple[str, ...]]:
    return {c.key for c in cells(StudySettings.quick_grid(), ROBOT)}


def _run_study(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "delta_study"), *args], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _check_outputs(out: Path) -> list[dict]:
    rows = read_table(out / "study.csv")
    assert {tuple(str(r[k]) for k in study.KEY_COLUMNS) for r in rows} == _quick_cells()
    assert len(rows) == len(_quick_cells())
    assert all(r["steps"] == 300 and math.isfinite(r["rmse_norm"]) for r in rows)
    for name in ("command_delay.png", "current_loop.png", "m_bar.png", "stability_map.png",
                 "study.md", "runs.json"):
        assert (out / name).stat().st_size > 0, name
    text = (out / "study.md").read_text()
    assert "Command: `delta_study --quick" in text and "episodes/s" in text
    return rows


class _Group:
    """A process in its own process group, ended by SIGTERM, then SIGKILL."""

    def __init__(self, argv: list[str], log: Path) -> None:
        self.log = log
        with log.open("wb") as out:
            self.proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                                         start_new_session=True)

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)


@pytest.mark.nodes
@pytest.mark.slow
def test_quick_study_on_an_external_scheduler_and_worker(tmp_path: Path) -> None:
    from distributed import Client

    scheduler_file = tmp_path / "scheduler.json"
    scheduler = _Group([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                        "--no-dashboard", "--scheduler-file", str(scheduler_file)],
                       tmp_path / "scheduler.log")
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() or not scheduler_file.read_text().strip():
            assert time.monotonic() < deadline, scheduler.log.read_text()[-2000:]
            assert scheduler.proc.poll() is None, scheduler.log.read_text()[-2000:]
            time.sleep(0.2)
        address = json.loads(scheduler_file.read_text())["address"]
        worker = _Group([str(BIN / "dask"), "worker", "--scheduler-file", str(scheduler_file),
                         "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                         "--name", "external-worker"], tmp_path / "worker.log")
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(1, timeout=60)
            external = set(client.scheduler_info()["workers"])
        result = _run_study("--quick", "--scheduler", address, "--out", str(tmp_path / "out"))
        assert result.returncode == 0, result.stdout + result.stderr
        rows = _check_outputs(tmp_path / "out")
        assert {r["worker"] for r in rows} <= external        # every episode ran out there
        assert f"on {address}" in result.stdout
        assert "ETA" in result.stderr and "ep/s" in result.stderr
    finally:
        for proc in (worker, scheduler):
            if proc is not None:
                proc.stop()


@pytest.mark.nodes
@pytest.mark.slow
def test_quick_study_on_the_default_local_cluster_resumes(tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = _run_study("--quick", "--out", str(out))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "LocalCluster" in result.stdout
    rows = _check_outputs(out)
    assert all(r["worker"].startswith("tcp://127.0.0.1:") for r in rows)
    table = (out / "study.csv").read_text()
    # Nothing left to do: no episode runs, the table stays as it was.
    again = _run_study("--quick", "--out", str(out), "--no-figures")
    assert again.returncode == 0, again.stderr
    assert f"{len(rows)} already in" in again.stdout and "0 to run" in again.stdout
    assert (out / "study.csv").read_text() == table
    # An interrupted study: the last rows lost; only those cells run again.
    lines = table.splitlines()
    (out / "study.csv").write_text("\n".join(lines[:-3]) + "\n")
    resumed = _run_study("--quick", "--out", str(out), "--no-figures", "--workers", "1")
    assert resumed.returncode == 0, resumed.stderr
    assert "3 to run" in resumed.stdout
    after = read_table(out / "study.csv")
    assert len(after) == len(rows)
    by_key = {tuple(str(r[k]) for k in study.KEY_COLUMNS): r for r in rows}
    for r in after:                                     # the rerun cells are the same runs
        key = tuple(str(r[k]) for k in study.KEY_COLUMNS)
        assert r["rmse_norm"] == by_key[key]["rmse_norm"]
    with (out / "study.csv").open() as stream:
        assert next(csv.reader(stream)) == list(COLUMNS)
    assert np.isfinite([r["wall_s"] for r in after]).all()


@pytest.mark.nodes
def test_an_unreachable_scheduler_is_a_clear_error(tmp_path: Path) -> None:
    result = _run_study("--quick", "--scheduler", "tcp://127.0.0.1:9", "--connect-timeout",
                        "2", "--out", str(tmp_path), timeout=120)
    assert result.returncode == 1
    assert "cannot reach the scheduler tcp://127.0.0.1:9" in result.stderr
