"""An animation of a recorded run: the Delta in 3D over its reference path, the joint errors
below, a progress bar (``delta_analyze --animate``). matplotlib (Agg) only, no ROS.

The robot is drawn from the bag's measured joint angles through the same forward
kinematics and geometry as the live markers (:func:`delta_viz.markers.robot_pose`); the
reference path is the bag's ``/reference_pose`` (else the forward kinematics of the
``/reference`` angles), the actual path the plate's own trail. Frame ``k`` shows plant
time ``t_k = k * speed / fps`` from the first paired sample, so a run of ``T`` seconds
gives ``floor(T * fps / speed) + 1`` frames (:func:`frame_times`), whatever the machine.

Output: MP4 (H.264) through the ``ffmpeg`` that ``imageio-ffmpeg`` ships (or one on the
PATH), else an animated GIF (Pillow), chosen by :func:`pick_format`. Each frame redraws
only what moves (blitting over a background rendered once), so a frame costs a few
milliseconds, and the main job can write one animation per scenario cheaply
(docs/visualization.md gives the measured cost).
"""

from __future__ import annotations

import math
import os
import shutil
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from delta_traj.kinematics import KinematicsError
from delta_viz.markers import FloatArray, SceneStyle, law_title, robot_pose

FORMATS = ("auto", "mp4", "gif")
DEFAULT_FPS = 15.0
#: Pixels of the animation (multiples of 16: H.264 macro blocks, no rescaling).
WIDTH, HEIGHT = 640, 480
DPI = 80
Progress = Callable[[int, int], None]


class AnimationError(ValueError):
    """The animation cannot be made (no samples, bad speed or fps, unwritable output)."""


def plates_where_closed(style: SceneStyle, q: FloatArray) -> tuple[FloatArray, np.ndarray]:
    """Plate centres (n, 3) of the angles ``q`` (n, 3) and the mask of the rows whose loops
    close (elsewhere the plate is NaN): one vectorised call, row by row only if it fails."""
    q = np.asarray(q, dtype=float).reshape(-1, 3)
    try:
        return robot_pose(style, q).plate.reshape(-1, 3), np.ones(len(q), dtype=bool)
    except (KinematicsError, ValueError):
        plates = np.full((len(q), 3), np.nan)
        ok = np.zeros(len(q), dtype=bool)
        for i, row in enumerate(q):
            try:
                plates[i] = robot_pose(style, row).plate
                ok[i] = True
            except (KinematicsError, ValueError):
                continue
        return plates, ok


@dataclass(frozen=True)
class RunTrack:
    """What an animation shows, from one bag (:meth:`from_series`)."""

    title: str
    t: FloatArray            # (n,) seconds since the first paired sample
    q: FloatArray            # (n, 3) measured joint angles
    error: FloatArray        # (n, 3) e = q_d - q, rad
    reference_path: FloatArray  # (m, 3) desired plate path, base frame

    @classmethod
    def from_series(cls, series: Any, style: SceneStyle) -> RunTrack:
        """From a :class:`delta_bag.analysis.RunSeries` (what ``delta_analyze`` reads)."""
        g = style.geometry
        if series.plate_ref is not None and len(series.plate_ref) >= 2:
            path = g.task_to_base(series.plate_ref)
        else:
            path = robot_pose(style, series.q_d).plate
        title = " ".join(p for p in (law_title(series.law) if series.law else "",
                                     series.scenario) if p)
        return cls(title=title, t=series.seconds(series.stamps_ns), q=series.q,
                   error=series.error, reference_path=path)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0


def frame_times(duration_s: float, fps: float, speed: float) -> FloatArray:
    """Plant times (s) of the frames: ``k * speed / fps`` up to ``duration_s``."""
    if not (math.isfinite(fps) and fps > 0):
        raise AnimationError(f"fps must be a positive number, got {fps}")
    if not (math.isfinite(speed) and speed > 0):
        raise AnimationError(f"speed must be a positive number, got {speed}")
    step = speed / fps
    count = math.floor(duration_s / step + 1e-9) + 1
    return np.arange(count) * step


def ffmpeg_executable() -> str | None:
    """An ffmpeg to encode MP4 with: imageio-ffmpeg's (its wheel ships one), else one on
    the PATH, else None."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return shutil.which("ffmpeg")


def pick_format(requested: str = "auto", ffmpeg: str | bool | None = True) -> str:
    """``mp4`` or ``gif``: ``auto`` is MP4 where an encoder exists (``ffmpeg`` True: look
    for one; a path or None: that answer), else GIF. ``mp4`` without an encoder is an
    :class:`AnimationError`."""
    if requested not in FORMATS:
        raise AnimationError(f"format must be one of {', '.join(FORMATS)}, not {requested!r}")
    exe = ffmpeg_executable() if ffmpeg is True else ffmpeg or None
    if requested == "gif":
        return "gif"
    if exe is None:
        if requested == "mp4":
            raise AnimationError("no MP4 encoder (install imageio-ffmpeg or ffmpeg); "
                                 "use --animate-format gif")
        return "gif"
    return "mp4"


class _Scene:
    """The figure: 3D robot above, joint errors below, a progress bar; blitted per frame."""

    def __init__(self, track: RunTrack, style: SceneStyle, speed: float) -> None:
        self.track, self.style, self.speed = track, style, speed
        self.fig = Figure(figsize=(WIDTH / DPI, HEIGHT / DPI), dpi=DPI)
        self.canvas = FigureCanvasAgg(self.fig)
        ax = self.ax3d = self.fig.add_axes((0.0, 0.30, 1.0, 0.70), projection="3d")
        g = style.geometry
        base = style.base_triangle
        ax.plot(*np.vstack([base, base[:1]]).T, color="0.35", lw=2.5)
        path = track.reference_path
        ax.plot(*path.T, color="tab:red", lw=1.0, alpha=0.8, label="reference path")
        sample = track.q[:: max(len(track.q) // 400, 1)]
        plates, ok = plates_where_closed(style, sample)
        if not ok.any():
            raise AnimationError("no sample's joint angles close the loops of this robot "
                                 "(a bag of another robot, or of another robot.yaml?)")
        elbows = g.elbows(sample[ok]).reshape(-1, 3)
        lo = np.minimum(np.minimum(elbows.min(axis=0), plates[ok].min(axis=0)),
                        np.nanmin(path, axis=0))
        hi = np.maximum(elbows.max(axis=0), base.max(axis=0))
        centre, half = (lo + hi) / 2.0, float(np.max(hi - lo)) / 2.0 * 1.05
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_box_aspect((1, 1, 1), zoom=1.3)
        ax.view_init(elev=14, azim=-60)
        ax.set_axis_off()
        self.fig.text(0.02, 0.95, track.title, fontsize=11)
        ax.legend(loc="upper right", fontsize=8, frameon=False)
        # One line per colour, segments apart by NaN: 4 draws per frame instead of 11.
        self.arms = ax.plot([], [], [], color="tab:orange", lw=3.5)[0]
        self.rods = ax.plot([], [], [], color="tab:blue", lw=1.5)[0]
        self.plate = ax.plot([], [], [], color="tab:green", lw=2.5)[0]
        self.trail = ax.plot([], [], [], color="goldenrod", lw=1.5)[0]
        self.radius = g.plate_radius
        # The joint errors under it, whole run, with a cursor.
        strip = self.strip = self.fig.add_axes((0.09, 0.10, 0.88, 0.20))
        err_mrad = track.error * 1e3
        for j in range(3):
            strip.plot(track.t, err_mrad[:, j], lw=0.8, label=f"joint {j + 1}")
        strip.set_xlim(track.t[0], track.t[-1] if track.t[-1] > track.t[0] else 1.0)
        strip.set_ylabel("e [mrad]", fontsize=8)
        strip.tick_params(labelsize=7)
        strip.legend(loc="upper right", fontsize=7, ncol=3, frameon=False)
        self.cursor = strip.axvline(track.t[0], color="k", lw=1.0)
        # Progress bar and clock.
        self.fig.add_artist(Rectangle((0.09, 0.025), 0.88, 0.02, transform=self.fig.transFigure,
                                      facecolor="0.9", edgecolor="0.5", lw=0.5))
        self.bar = Rectangle((0.09, 0.025), 0.0, 0.02, transform=self.fig.transFigure,
                             facecolor="tab:blue")
        self.fig.add_artist(self.bar)
        self.clock = self.fig.text(0.02, 0.905, "", fontsize=9)
        self.warning = self.fig.text(0.02, 0.86, "joint angles do not close the loops here",
                                     fontsize=9, color="tab:red", visible=False)
        self.animated = [self.arms, self.rods, self.plate, self.trail, self.cursor,
                         self.bar, self.clock, self.warning]
        for artist in self.animated:
            artist.set_animated(True)
        self.canvas.draw()
        self.background = self.canvas.copy_from_bbox(self.fig.bbox)

    def render(self, t: float, index: int) -> np.ndarray:
        """The RGBA pixels (HEIGHT, WIDTH, 4) of the frame at plant time ``t`` (sample
        ``index``); a view of the canvas, valid until the next call."""
        track, style = self.track, self.style
        try:
            pose = robot_pose(style, track.q[index])
        except (KinematicsError, ValueError):
            pose = None  # these angles do not close the loops: no robot in this frame
        nothing = ([], [], [])
        if pose is not None:
            self.arms.set_data_3d(*_segments(np.stack([pose.shoulders, pose.elbows], axis=1)))
            self.rods.set_data_3d(*_segments(pose.rods.reshape(6, 2, 3)))
            plate = np.vstack([pose.plate_triangle, pose.plate_triangle[:1]])
            self.plate.set_data_3d(*plate.T)
        else:
            for line in (self.arms, self.rods, self.plate):
                line.set_data_3d(*nothing)
        start = max(0, index - 2000)  # the last 2 s of the actual path
        trail, ok = plates_where_closed(style, track.q[start:index + 1:10])
        trail = trail[ok]
        if pose is not None:
            trail = np.vstack([trail, pose.plate])
        self.trail.set_data_3d(*trail.T)
        self.warning.set_visible(pose is None)
        self.cursor.set_xdata([track.t[index], track.t[index]])
        total = track.duration
        fraction = 0.0 if total <= 0 else min(max((t - track.t[0]) / total, 0.0), 1.0)
        self.bar.set_width(0.88 * fraction)
        self.clock.set_text(f"t = {t:5.2f} / {total:.2f} s  (x{self.speed:g})")
        self.canvas.restore_region(self.background)
        for artist in self.animated:
            if artist.get_visible():
                (artist.axes or self.fig).draw_artist(artist)
        self.canvas.blit(self.fig.bbox)
        return np.asarray(self.canvas.buffer_rgba())


def _segments(ends: FloatArray) -> FloatArray:
    """x, y, z rows of line segments ``ends`` (n, 2, 3) joined by NaN breaks (one line)."""
    n = ends.shape[0]
    out = np.full((n, 3, 3), np.nan)
    out[:, :2] = ends
    return out.reshape(-1, 3).T


def _write_mp4(frames: Any, path: Path, fps: float, ffmpeg: str) -> None:
    import imageio_ffmpeg

    os.environ.setdefault("IMAGEIO_FFMPEG_EXE", ffmpeg)
    writer = imageio_ffmpeg.write_frames(str(path), (WIDTH, HEIGHT), fps=fps, codec="libx264",
                                         pix_fmt_in="rgba", pix_fmt_out="yuv420p",
                                         macro_block_size=16, ffmpeg_log_level="error",
                                         output_params=["-preset", "veryfast", "-crf", "28"])
    writer.send(None)  # start ffmpeg
    try:
        for frame in frames:
            writer.send(frame)
    finally:
        writer.close()


def _write_gif(frames: Any, path: Path, fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(f[:, :, :3]).quantize(colors=64,
                                                     method=Image.Quantize.MEDIANCUT)
              for f in frames]
    if not images:
        raise AnimationError("no frame to write")
    images[0].save(path, save_all=True, append_images=images[1:], loop=0,
                   duration=max(round(1000.0 / fps), 20), optimize=False)


def text_progress(label: str, stream: Any = None) -> Progress:
    """A progress bar on ``stream`` (default: stderr; one line rewritten):
    ``label [#####.....] k/n``."""

    def show(done: int, total: int) -> None:
        out = stream if stream is not None else sys.stderr
        width = 30
        filled = round(width * done / max(total, 1))
        end = "\n" if done >= total else ""
        out.write(f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total}{end}")
        out.flush()

    return show


def animate_track(track: RunTrack, style: SceneStyle, out: str | os.PathLike[str], *,
                  fps: float = DEFAULT_FPS, speed: float = 1.0, fmt: str = "auto",
                  progress: Progress | None = None) -> Path:
    """Write the animation of ``track``; the file written (``out`` with the format's
    suffix). Raises :class:`AnimationError`."""
    if len(track.t) < 2:
        raise AnimationError("the run has fewer than 2 paired samples")
    times = frame_times(track.duration, fps, speed)
    ffmpeg = ffmpeg_executable() if fmt != "gif" else None
    kind = pick_format(fmt, ffmpeg)
    path = Path(out).with_suffix(f".{kind}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AnimationError(f"cannot write to {path.parent}: {exc.strerror or exc}") from None
    scene = _Scene(track, style, speed)
    indices = np.minimum(np.searchsorted(track.t, track.t[0] + times, side="right") - 1,
                         len(track.t) - 1).clip(0)

    def frames() -> Any:
        for k, (t, i) in enumerate(zip(times, indices, strict=True)):
            yield scene.render(float(track.t[0] + t), int(i))
            if progress is not None:
                progress(k + 1, len(times))

    try:
        if kind == "mp4":
            assert ffmpeg is not None
            _write_mp4(frames(), path, fps, ffmpeg)
        else:
            _write_gif(frames(), path, fps)
    except OSError as exc:
        raise AnimationError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path


def count_frames(path: str | os.PathLike[str]) -> int:
    """Frames of an animation file written here (MP4 through ffmpeg, GIF through Pillow)."""
    path = Path(path)
    if path.suffix == ".gif":
        from PIL import Image

        with Image.open(path) as image:
            return int(image.n_frames)
    import imageio_ffmpeg

    return int(imageio_ffmpeg.count_frames_and_secs(str(path))[0])


@dataclass(frozen=True)
class AnimationJob:
    """One animation to write (picklable: it may run in another process)."""

    track: RunTrack
    style: SceneStyle
    out: Path
    fps: float = DEFAULT_FPS
    speed: float = 1.0
    fmt: str = "auto"
    progress_label: str | None = None  # a progress bar on stderr under this label

    def check(self) -> None:
        """Raise :class:`AnimationError` now for what would fail later (fps, speed, format,
        too few samples)."""
        if len(self.track.t) < 2:
            raise AnimationError("the run has fewer than 2 paired samples")
        frame_times(self.track.duration, self.fps, self.speed)
        if self.fmt not in FORMATS:
            raise AnimationError(f"format must be one of {', '.join(FORMATS)}, "
                                 f"not {self.fmt!r}")

    def run(self) -> Path:
        progress = None if self.progress_label is None else text_progress(self.progress_label)
        return animate_track(self.track, self.style, self.out, fps=self.fps, speed=self.speed,
                             fmt=self.fmt, progress=progress)


def run_jobs(jobs: Sequence[AnimationJob]) -> list[Path]:
    """Write the animations one after the other; the files written."""
    return [job.run() for job in jobs]


class BackgroundAnimations:
    """Animations written by one worker process while the caller does something else (the
    figures of ``delta_analyze``: both are single-threaded, and the machine has a core to
    spare); :meth:`result` waits for them. ``spawn``, not ``fork``: the caller may hold DDS
    threads (the runner). With one core, or ``background=False``, they run in
    :meth:`result` instead."""

    def __init__(self, jobs: Sequence[AnimationJob], background: bool = True) -> None:
        self.jobs = list(jobs)
        self._future: Any = None
        self._pool: Any = None
        if background and self.jobs and (os.cpu_count() or 1) > 1:
            import concurrent.futures
            import multiprocessing

            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=1, mp_context=multiprocessing.get_context("spawn"))
            self._future = self._pool.submit(run_jobs, self.jobs)

    def result(self) -> list[Path]:
        """The files written (:class:`AnimationError` as the jobs raised it)."""
        if self._future is None:
            return run_jobs(self.jobs)
        try:
            return self._future.result()
        finally:
            self._pool.shutdown()
