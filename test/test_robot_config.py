"""RobotConfig: robot.yaml parsed once into typed sections (issue 14, item 9)."""

from __future__ import annotations

import copy
import dataclasses
import pathlib
import re

import numpy as np
import pytest
import yaml

from delta_common.config import config_path, load_robot
from delta_common.robot_config import (
    RobotConfig,
    RobotConfigError,
    as_robot_config,
    field_docs,
    load_robot_config,
)
from delta_experiment.headless import run_episode
from delta_traj import kinematics

RAW = load_robot()
REPO = pathlib.Path(__file__).resolve().parent.parent


def _flatten(mapping: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in mapping.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def test_every_key_of_the_shipped_file_is_parsed_with_its_value() -> None:
    cfg = load_robot_config()
    parsed = _flatten(cfg.to_mapping())
    for key, value in _flatten(RAW).items():
        assert key in parsed, key
        if isinstance(value, list):
            assert parsed[key] == [float(v) for v in value], key
        elif isinstance(value, str) and key != "disturbances.force.kind":
            assert parsed[key] == float(value), key   # YAML 1.1 reads 1.0e4 as a string
        else:
            assert parsed[key] == value, key
    assert RobotConfig.from_mapping(cfg.to_mapping()) == cfg
    assert cfg.gear.ratio == 12.0 and cfg.encoder.counts_per_rev == 4096
    assert cfg.period_ns == 1_000_000


def test_every_key_has_a_description() -> None:
    docs = field_docs()
    assert len(docs) == len({key for key, _, _ in docs})
    assert all(doc for _, _, doc in docs)
    keys = {key for key, _, _ in docs}
    assert {"gear.ratio", "motor.resistance", "disturbances.force.vector"} <= keys


def _broken(edit) -> dict:
    raw = copy.deepcopy(RAW)
    edit(raw)
    return raw


@pytest.mark.parametrize(("edit", "key", "problem"), [
    (lambda r: r["motor"].pop("resistance"), "motor.resistance", "missing"),
    (lambda r: r.pop("masses"), "masses.plate", "missing"),
    (lambda r: r["gear"].update(stifness=1.0), "gear.stifness", "unknown key"),
    (lambda r: r.update(colour="red"), "colour", "unknown key"),
    (lambda r: r["motor"].update(torque_constant="abc"), "motor.torque_constant",
     "must be a number"),
    (lambda r: r["motor"].update(resistance=-1.0), "motor.resistance", "must be > 0"),
    (lambda r: r["gear"].update(efficiency=1.2), "gear.efficiency", "must be <= 1"),
    (lambda r: r["friction"].update(viscous=float("nan")), "friction.viscous",
     "must be finite"),
    (lambda r: r["encoder"].update(counts_per_rev=4096.5), "encoder.counts_per_rev",
     "must be an integer"),
    (lambda r: r["encoder"].update(counts_per_rev=True), "encoder.counts_per_rev",
     "must be an integer"),
    (lambda r: r.update(gravity=True), "gravity", "must be a number"),
    (lambda r: r["masses"].update(plate=None), "masses.plate", "must not be null"),
    (lambda r: r["geometry"].update(arm_angles_deg=[0.0, 120.0]), "geometry.arm_angles_deg",
     "must hold 3 numbers"),
    (lambda r: r["joint_limits"].update(lower=2.0), "joint_limits.lower",
     "must be below joint_limits.upper"),
    (lambda r: r["disturbances"]["force"].update(kind="ramp"), "disturbances.force.kind",
     "must be one of"),
    (lambda r: r.update(motor=[1, 2]), "motor", "must be a mapping"),
])
def test_a_bad_key_is_named(edit, key: str, problem: str) -> None:
    with pytest.raises(RobotConfigError) as info:
        RobotConfig.from_mapping(_broken(edit))
    assert info.value.key == key
    assert f"{key}: {problem}" in str(info.value)


def test_a_file_error_names_the_file_and_the_key(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(_broken(lambda r: r["gear"].update(ratio=0.0))))
    with pytest.raises(RobotConfigError, match=re.escape(f"{path}: gear.ratio: must be > 0")):
        load_robot_config(path)


def test_absent_optional_keys_take_their_defaults() -> None:
    raw = _broken(lambda r: (r.pop("disturbances"), r.pop("gravity"),
                             r["simulation"].pop("erp"), r["geometry"].pop("task_frame_z")))
    cfg = RobotConfig.from_mapping(raw)
    assert cfg.gravity == 9.81 and cfg.simulation.erp == 0.8
    assert cfg.geometry.task_frame_z == 0.0
    assert cfg.disturbances.force.kind == "none" and cfg.disturbances.payload_mass == 0.0


def test_overrides_are_checked_and_leave_the_original_alone() -> None:
    cfg = load_robot_config()
    fine = cfg.with_overrides({"encoder.counts_per_rev": 1024, "gravity": 0.0})
    assert fine.encoder.counts_per_rev == 1024 and fine.gravity == 0.0
    assert cfg.encoder.counts_per_rev == 4096 and cfg.gravity == 9.81
    with pytest.raises(RobotConfigError, match=r"encoder\.count_per_rev: unknown key"):
        cfg.with_overrides({"encoder.count_per_rev": 1024})
    with pytest.raises(RobotConfigError, match=r"gear\.ratio: must be > 0"):
        cfg.with_overrides({"gear.ratio": -1})
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.gear.ratio = 2.0  # type: ignore[misc]


def test_entry_points_take_a_config_or_a_mapping() -> None:
    assert as_robot_config(RAW) == as_robot_config(None) == load_robot_config(
        config_path("robot"))
    with pytest.raises(TypeError):
        as_robot_config("robot.yaml")  # type: ignore[arg-type]
    a = run_episode("tdcfos", "scenario1", robot_cfg=RAW, max_steps=60)
    b = run_episode("tdcfos", "scenario1", robot_cfg=load_robot_config(), max_steps=60)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.tau, b.tau)


def test_a_script_changes_one_key_of_the_yaml_and_passes_it_in() -> None:
    coarse = copy.deepcopy(RAW)
    coarse["encoder"]["counts_per_rev"] = 64
    record = run_episode("tdcfos", "scenario1", robot_cfg=coarse, max_steps=300)
    resolution = 2.0 * np.pi / (64 * RAW["gear"]["ratio"])
    counts = (record.q - record.q[0]) / resolution
    np.testing.assert_allclose(counts, np.rint(counts), atol=1e-9)   # the key was honoured
    assert np.any(np.abs(record.q - record.q_true) > 0.1 * resolution)


def test_geometry_is_built_once_per_episode(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    original = kinematics.DeltaGeometry.from_config.__func__

    def counting(cls, robot):
        calls.append(1)
        return original(cls, robot)

    monkeypatch.setattr(kinematics.DeltaGeometry, "from_config", classmethod(counting))
    run_episode("tdcios", "scenario1", max_steps=20)
    assert len(calls) == 1


def test_no_runtime_module_reads_the_raw_robot_dict() -> None:
    """Only delta_common.config may load the raw YAML; everything else parses RobotConfig."""
    offenders = []
    pattern = re.compile(r"\bload_robot\(|\b(robot|robot_cfg|cfg|self\.robot)(\.get\(|\[)")
    for path in REPO.glob("delta_*/**/*.py"):
        if path.name == "config.py" and path.parent.name == "delta_common":
            continue
        for number, line in enumerate(path.read_text().splitlines(), start=1):
            if pattern.search(line):
                offenders.append(f"{path.relative_to(REPO)}:{number}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def test_the_hardware_like_profile_tags_every_effect_with_its_class() -> None:
    """Every value that differs from robot.yaml says which catalogue class it is from."""
    shipped = _flatten(load_robot_config().to_mapping())
    path = config_path("robot_hardware_like")
    hardware = _flatten(load_robot_config(path).to_mapping())
    changed = {key for key in hardware if hardware[key] != shipped[key]}
    assert {"actuation.command_delay_steps", "motor.current_loop_bandwidth_hz",
            "gear.stiffness", "gear.backlash_deg", "friction.static", "motor.torque_ripple",
            "encoder.noise_std_counts", "simulation.substeps"} <= changed
    lines = path.read_text().splitlines()
    for key in changed:
        leaf = key.split(".")[-1]
        line = next(line for line in lines if line.strip().startswith(f"{leaf}:"))
        tag = line.split("[assumption", 1)
        assert len(tag) == 2 and tag[1].startswith(":") and len(tag[1]) > 20, line


@pytest.mark.nodes  # runs delta_experiment (seeded statistics in worker processes)
def test_delta_experiment_runs_the_robot_config_file_it_is_given(tmp_path: pathlib.Path) -> None:
    from delta_experiment.cli import main

    raw = copy.deepcopy(RAW)
    raw["actuation"]["command_delay_steps"] = 1
    path = tmp_path / "robot_delayed.yaml"
    path.write_text(yaml.safe_dump(raw))
    code = main(["--headless", "--robot-config", str(path), "--laws", "tdcfos", "--scenarios",
                 "scenario1", "--max-steps", "80", "--seeds", "0", "--out", str(tmp_path)])
    assert code == 0
    saved = np.load(next(tmp_path.glob("headless-*/scenario1_tdcfos.npz")))
    record = run_episode("tdcfos", "scenario1", robot_cfg=raw, max_steps=80)
    np.testing.assert_array_equal(saved["q"], record.q)
    assert not np.array_equal(record.q, run_episode("tdcfos", "scenario1", max_steps=80).q)
    assert main(["--headless", "--robot-config", str(tmp_path / "missing.yaml")]) == 2
