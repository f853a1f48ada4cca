"""``delta_analyze --animate``: frame counts, formats, speed, bad input (delta_viz.animation)."""

from __future__ import annotations

import numpy as np
import pytest
from support.synthetic import SyntheticRun, make_run, write_run_bag

from delta_bag.analyze import main as analyze_main
from delta_common.config import load_scenarios
from delta_common.robot_config import load_robot_config
from delta_traj.kinematics import DeltaGeometry
from delta_traj.trajectory import JointReference, PickAndPlaceTrajectory
from delta_viz.animation import (
    AnimationError,
    count_frames,
    ffmpeg_executable,
    frame_times,
    pick_format,
)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    """2 s of scenario 1 (angles of the real path, a small error), as the recorder writes."""
    robot, scenarios = load_robot_config(), load_scenarios()
    geometry = DeltaGeometry.from_config(robot)
    trajectory = PickAndPlaceTrajectory.from_config(scenarios, "scenario1")
    stamps = np.arange(2000, dtype=np.int64) * 1_000_000
    t = stamps / 1e9
    q_d = JointReference(geometry, trajectory, check_step=None).sample(t)[0]
    error = 1e-4 * np.sin(2 * np.pi * 3 * t)[:, None] * np.ones(3)
    plate_d = trajectory.cartesian(t)[0]
    run = SyntheticRun(stamps, q_d, q_d - error, np.zeros((2000, 3)), plate_d, plate_d)
    return write_run_bag(tmp_path_factory.mktemp("anim") / "scenario1_tdcfos", run)


def test_frame_times() -> None:
    assert len(frame_times(2.0, 15.0, 1.0)) == 31  # 0, 1/15, ..., 2 s
    assert len(frame_times(1.999, 15.0, 1.0)) == 30
    assert len(frame_times(2.0, 10.0, 2.0)) == 11  # twice real time: 0.2 s per frame
    assert np.allclose(np.diff(frame_times(3.0, 12.0, 0.5)), 0.5 / 12.0)
    for fps, speed in ((0.0, 1.0), (15.0, -1.0), (float("nan"), 1.0)):
        with pytest.raises(AnimationError):
            frame_times(1.0, fps, speed)


def test_format_choice() -> None:
    assert pick_format("auto", "/usr/bin/ffmpeg") == "mp4"
    assert pick_format("auto", None) == "gif"  # no encoder: GIF
    assert pick_format("gif", "/usr/bin/ffmpeg") == "gif"
    with pytest.raises(AnimationError, match="no MP4 encoder"):
        pick_format("mp4", None)
    with pytest.raises(AnimationError):
        pick_format("avi")


@pytest.mark.nodes
@pytest.mark.skipif(ffmpeg_executable() is None, reason="no ffmpeg (imageio-ffmpeg)")
def test_animate_writes_an_mp4_of_the_expected_frames(bag, tmp_path, capsys) -> None:
    code = analyze_main([str(bag), "--animate", "--out", str(tmp_path), "--speed", "2",
                         "--fps", "10", "--no-figures"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    path = tmp_path / "animation_scenario1_tdcfos.mp4"
    assert f"wrote {path}" in captured.out
    # 2 s of plant time (stamps 0 .. 1.999 s) at twice real time, 10 fps.
    assert count_frames(path) == len(frame_times(1.999, 10.0, 2.0)) == 10
    assert "[##############################] 10/10" in captured.err  # the progress bar


def test_gif_frames_move_and_show_a_progress_bar(bag, tmp_path) -> None:
    from PIL import Image

    assert analyze_main([str(bag), "--animate", "--animate-format", "gif", "--no-figures",
                         "--out", str(tmp_path), "--fps", "5", "--no-progress"]) == 0
    path = tmp_path / "animation_scenario1_tdcfos.gif"
    assert count_frames(path) == len(frame_times(1.999, 5.0, 1.0)) == 10
    with Image.open(path) as gif:
        frames = []
        for i in (0, 9):
            gif.seek(i)
            frames.append(np.asarray(gif.convert("RGB"), dtype=float))
    first, last = frames
    assert first.shape == (480, 640, 3) and first.std() > 10  # a picture, not a blank
    moved = np.abs(first - last).mean(axis=2) > 30
    assert moved[:330].mean() > 0.002  # the robot moved (upper 70 %: the 3D view)
    bar = slice(int(480 * (1 - 0.045)), int(480 * (1 - 0.025)))  # the progress bar's rows
    assert moved[bar, 58:620].mean() > 0.8  # empty in the first frame, full in the last


def test_bad_speed_is_one_line_exit_2(bag, tmp_path, capsys) -> None:
    assert analyze_main([str(bag), "--animate", "--speed", "0", "--no-figures",
                         "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "speed must be a positive number" in err and "Traceback" not in err
    assert not list(tmp_path.glob("animation_*"))


def test_bag_of_another_robot_is_refused_in_one_line(tmp_path, capsys) -> None:
    """Angles that close no loop of this robot (make_run's sines): a clear error."""
    bag = write_run_bag(tmp_path / "scenario1_tdcfos", make_run(0.5))
    assert analyze_main([str(bag), "--animate", "--no-figures",
                         "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "no sample's joint angles close the loops" in err and "Traceback" not in err


@pytest.mark.nodes  # starts a process (the worker)
def test_animation_in_a_worker_beside_the_figures(bag, tmp_path, capfd) -> None:
    """With figures, the animation is written by a worker process meanwhile (spawned);
    its progress bar comes on the same stderr."""
    assert analyze_main([str(bag), "--animate", "--out", str(tmp_path), "--fps", "4"]) == 0
    captured = capfd.readouterr()
    assert (tmp_path / "tracking_error_scenario1.png").exists()
    path = tmp_path / "animation_scenario1_tdcfos.mp4"
    if ffmpeg_executable() is None:
        path = path.with_suffix(".gif")
    assert f"wrote {path}" in captured.out
    assert count_frames(path) == len(frame_times(1.999, 4.0, 1.0)) == 8
    assert "] 8/8" in captured.err
