"""The Delta robot as 3D markers, from measured joint angles through the kinematics. No ROS.

Everything here is plain NumPy; :mod:`delta_viz.node` turns the :class:`MarkerSpec` rows into
``visualization_msgs/Marker`` messages, and :mod:`delta_viz.animation` draws the same
:class:`RobotPose` with matplotlib, so a bag's animation and the live markers show one
geometry.

Frame: the base frame of :mod:`delta_traj.kinematics` (origin at the centre of the base
plane, z up; ``frame_id`` ``base``). The pose of a sample is the forward kinematics
(:func:`delta_traj.kinematics.forward`, the closure of the three spheres of radius ``L_b``
around ``E_i - r u_i``) of its *measured* joint angles, never the plant's own plate: the
markers show what the encoders say, over the simulator and over the CAN bridge alike.

One frame holds, by namespace (``ns``, id 0 unless said):

* ``base``: the base triangle, a closed line strip whose sides carry the three shoulder
  axes (tangent to the circle of radius ``base_radius`` at the shoulders); fixed, like
  ``desired_path``: both go out with the first frame and once per :data:`FIXED_EVERY_S`
  of plant time, and stay in the viewer in between (no lifetime);
* ``upper_arms``: a line list shoulder -> elbow ``E_i = R u_i + L_a (cos q_i u_i - sin q_i z)``;
* ``forearms``: a line list of the two rods of each parallelogram, ``parallelogram_width``
  apart along the shoulder axis ``v_i``, from ``E_i +- w/2 v_i`` to ``P + r u_i +- w/2 v_i``;
* ``joints``: a sphere list of shoulders and elbows;
* ``plate``: id 0 a cylinder whose pose is the plate centre ``P`` (forward kinematics);
  id 1 the plate triangle (sides through the forearm attachments ``P + r u_i``);
* ``desired_path``: the scenario's planned plate path (line strip);
* ``trail``: the actual plate path of the last ``trail_duration`` seconds (line strip,
  sampled every 20 ms of plant time and ending at the plate now, alpha fading from old
  to new);
* ``info``: a text with the law, the scenario, the plant time and the running RMSE per
  joint of ``e = q_d - q`` over every state paired with its reference (by stamp), in mrad.

Frames are due at a fixed rate of *plant* time (the samples' stamps): one at the first
sample of every interval ``[k / rate, (k + 1) / rate)``. In lockstep the markers of a bag
are therefore at exactly the configured rate whatever the machine's speed, and in realtime
(plant time = wall time) at that rate live.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from delta_common.robot_config import RobotConfig, as_robot_config
from delta_common.timebase import stamp_to_seconds
from delta_traj.kinematics import DeltaGeometry, KinematicsError, forward

FloatArray = NDArray[np.float64]
NS_PER_S = 1_000_000_000
#: Trail sampling (plant time): one plate position per 20 ms.
TRAIL_RATE_HZ = 50.0
#: The fixed markers (base triangle, desired path) go out with the first frame and then
#: once per this many seconds of plant time: they persist in the viewers (no lifetime),
#: and a viewer that joins or a bag that is seeked gets them back within this time.
#: Sending them in every frame tripled the bytes and the conversion cost of a frame.
FIXED_EVERY_S = 1.0
#: References kept for pairing with states (they come ahead of them, by ~20 steps).
REFERENCE_CAPACITY = 10_000
#: A state stamped further ahead of the last one than this (plus twice the wall time
#: between them) is rejected: plant time cannot jump so (same rule as delta_trajectory).
MAX_STAMP_JUMP_NS = 1_000_000_000
Rgba = tuple[float, float, float, float]

#: Colours (the URDF's link colours where a link has one, delta_sim.model.build_urdf).
GREY: Rgba = (0.3, 0.3, 0.3, 1.0)
ORANGE: Rgba = (0.8, 0.3, 0.1, 1.0)
BLUE: Rgba = (0.2, 0.4, 0.8, 1.0)
GREEN: Rgba = (0.1, 0.7, 0.2, 1.0)
DARK: Rgba = (0.15, 0.15, 0.15, 1.0)
RED: Rgba = (0.85, 0.1, 0.1, 0.8)
GOLD: Rgba = (0.95, 0.7, 0.1, 1.0)
WHITE: Rgba = (1.0, 1.0, 1.0, 1.0)



def law_title(label: str) -> str:
    """The tables' name of a law label (``tdcios_rv`` -> ``TDCIOS (q̇_d−q̇)``,
    delta_experiment.variants), else the label in capitals."""
    try:
        from delta_experiment.variants import VARIANTS

        return VARIANTS[label].title
    except (ImportError, KeyError):
        return label.upper()


class MarkerKind(IntEnum):
    """``visualization_msgs/Marker`` types used here (same numbers as the message's)."""

    CYLINDER = 3
    LINE_STRIP = 4
    LINE_LIST = 5
    SPHERE_LIST = 7
    TEXT_VIEW_FACING = 9


@dataclass
class MarkerSpec:
    """One marker, ROS-free: what :func:`delta_viz.node.to_marker` copies into a message.

    ``points`` (n, 3) and ``colors`` (n, 4) or None, in the base frame (m); ``position`` the
    pose's position (orientation is always the identity); ``scale`` as in the message
    (line width in x for lines, diameter for spheres, size for a cylinder, text height
    in z for a text).
    """

    ns: str
    kind: MarkerKind
    color: Rgba
    scale: tuple[float, float, float]
    points: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    colors: FloatArray | None = None
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    text: str = ""
    id: int = 0


@dataclass(frozen=True)
class SceneStyle:
    """Dimensions the markers need beyond :class:`DeltaGeometry` (from ``robot.yaml``)."""

    geometry: DeltaGeometry
    parallelogram_width: float = 0.04
    upper_arm_width: float = 0.016
    forearm_width: float = 0.006
    plate_thickness: float = 0.006

    @classmethod
    def from_config(cls, robot: RobotConfig | Mapping[str, Any]) -> SceneStyle:
        """From the robot description the plant is built from (a :class:`RobotConfig`, or a
        mapping shaped like ``config/robot.yaml``)."""
        cfg = as_robot_config(robot)
        width = cfg.geometry.parallelogram_width
        return cls(
            geometry=DeltaGeometry.from_config(cfg),
            parallelogram_width=0.04 if width is None else float(width),
            upper_arm_width=2.0 * cfg.links.upper_arm_tube_radius,
            forearm_width=2.0 * cfg.links.forearm_rod_radius,
        )

    @cached_property
    def base_triangle(self) -> FloatArray:
        """The base triangle's vertices (3, 3): sides along the shoulder axes."""
        return side_triangle((0.0, 0.0, 0.0), self.geometry.base_radius, self.geometry)

    @cached_property
    def plate_triangle_offsets(self) -> FloatArray:
        """The plate triangle's vertices relative to the plate centre (3, 3)."""
        return side_triangle((0.0, 0.0, 0.0), self.geometry.plate_radius, self.geometry)


@dataclass(frozen=True)
class RobotPose:
    """Every point of the robot for joint angles ``q`` of shape ``S + (3,)``, base frame (m).

    Arrays carry the leading shape ``S`` of ``q`` (none for one sample, ``(n,)`` for n).
    """

    q: FloatArray              # S + (3,) measured joint angles, rad
    shoulders: FloatArray      # (3, 3), fixed
    elbows: FloatArray         # S + (3, 3)
    plate: FloatArray          # S + (3,) plate centre P
    attachments: FloatArray    # S + (3, 3) P + r u_i
    rods: FloatArray           # S + (3, 2, 2, 3): arm, rod (-w/2, +w/2), (elbow end, plate end)
    base_triangle: FloatArray  # (3, 3), fixed
    plate_triangle: FloatArray  # S + (3, 3)


def _check_angles(q: ArrayLike) -> FloatArray:
    try:
        values = np.asarray(q, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("joint angles must be numbers") from None
    if values.shape[-1:] != (3,):
        raise ValueError(f"expected 3 joint angles per sample, got shape {values.shape}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"joint angles must be finite, got {values.tolist()}")
    return values


def _triple(values: Any, what: str = "joint angles") -> tuple[float, float, float]:
    """Three finite floats (plain Python: the per-sample path at 1 kHz), else ValueError."""
    try:
        a, b, c = (float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be three numbers") from None
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
        raise ValueError(f"{what} must be finite, got {[a, b, c]}")
    return a, b, c


def side_triangle(centre: ArrayLike, radius: float, geometry: DeltaGeometry) -> FloatArray:
    """Vertices (3, 3) of the triangle whose side ``i`` is the line through
    ``centre + radius u_i`` along ``v_i`` (the shoulder axis of arm ``i``); vertex ``i`` joins
    sides ``i`` and ``i + 1``. Arms at 0/120/240 deg give an equilateral triangle with its
    vertices at ``2 radius`` from the centre."""
    c = np.asarray(centre, dtype=float)
    u, v = geometry.radial, geometry.tangential
    vertices = np.zeros((3, 3))
    for i in range(3):
        j = (i + 1) % 3
        a, b = radius * u[i, :2], radius * u[j, :2]
        system = np.column_stack([v[i, :2], -v[j, :2]])
        t = np.linalg.solve(system, b - a)[0]
        vertices[i, :2] = a + t * v[i, :2]
    return vertices + c


def robot_pose(style: SceneStyle, q: ArrayLike) -> RobotPose:
    """The pose of every link for measured joint angles ``q`` (rad), shape ``S + (3,)``.

    The plate centre is :func:`delta_traj.kinematics.forward` of ``q`` (task frame) moved to
    the base frame; the elbows are :meth:`DeltaGeometry.elbows`. Raises ``ValueError`` for
    angles that are not finite triples and :class:`delta_traj.kinematics.KinematicsError`
    where the loops do not close.
    """
    g = style.geometry
    angles = _check_angles(q)
    plate = g.task_to_base(forward(g, angles))
    elbows = g.elbows(angles)
    attachments = plate[..., None, :] + g.plate_radius * g.radial
    half = 0.5 * style.parallelogram_width * g.tangential  # (3, 3)
    rods = np.stack([np.stack([elbows - half, attachments - half], axis=-2),
                     np.stack([elbows + half, attachments + half], axis=-2)], axis=-3)
    return RobotPose(
        q=angles, shoulders=g.shoulders(), elbows=elbows, plate=plate,
        attachments=attachments, rods=rods, base_triangle=style.base_triangle,
        plate_triangle=plate[..., None, :] + style.plate_triangle_offsets,
    )


def thin_polyline(points: ArrayLike, min_step: float) -> FloatArray:
    """The vertices of a polyline at least ``min_step`` apart along it (first and last
    kept): a dense sampling of a path with rests becomes a short line strip."""
    p = np.asarray(points, dtype=float)
    if len(p) < 3:
        return p.copy()
    kept = [0]
    last = p[0]
    for i in range(1, len(p) - 1):
        if np.linalg.norm(p[i] - last) >= min_step:
            kept.append(i)
            last = p[i]
    kept.append(len(p) - 1)
    return p[kept]


def planned_path(geometry: DeltaGeometry, trajectory: Any, *, sample_period: float = 0.002,
                 min_step: float = 0.004) -> FloatArray:
    """The plate path of a :class:`delta_traj.trajectory.PickAndPlaceTrajectory`, base frame,
    thinned to vertices ``min_step`` apart."""
    t = np.arange(0.0, trajectory.duration + sample_period, sample_period)
    p_task = trajectory.cartesian(np.minimum(t, trajectory.duration))[0]
    return thin_polyline(geometry.task_to_base(p_task), min_step)


class FrameClock:
    """Due once per interval ``[k / rate, (k + 1) / rate)`` of plant time (stamps in ns)."""

    def __init__(self, rate_hz: float) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"rate must be a positive number, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.last_index: int | None = None

    def index(self, stamp_ns: int) -> int:
        """The interval of ``stamp_ns``."""
        return math.floor(stamp_ns * self.rate_hz / NS_PER_S)

    def is_new(self, stamp_ns: int) -> bool:
        """Whether ``stamp_ns`` lies in an interval later than the last one marked (samples
        of older intervals, stamps going back, never are)."""
        return self.last_index is None or self.index(stamp_ns) > self.last_index

    def mark(self, stamp_ns: int) -> None:
        """Take the interval of ``stamp_ns``."""
        self.last_index = self.index(stamp_ns)

    def due(self, stamp_ns: int) -> bool:
        """:meth:`is_new`, and if so :meth:`mark`."""
        if not self.is_new(stamp_ns):
            return False
        self.mark(stamp_ns)
        return True


class RunningRmse:
    """RMSE per joint of every error added so far (the paper's RMSE, Tables 3-4)."""

    def __init__(self) -> None:
        self.sum_squares = [0.0, 0.0, 0.0]
        self.count = 0

    def add(self, error: tuple[float, float, float]) -> None:
        s = self.sum_squares
        s[0] += error[0] * error[0]
        s[1] += error[1] * error[1]
        s[2] += error[2] * error[2]
        self.count += 1

    @property
    def value(self) -> FloatArray | None:
        """The RMSE per joint (rad), or None before the first error."""
        if self.count == 0:
            return None
        return np.sqrt(np.array(self.sum_squares) / self.count)


class ReferenceBook:
    """Reference joint angles by stamp, until the state of the same stamp takes them.

    References come ahead of their states (the trajectory node publishes ``lookahead``
    steps ahead); :meth:`take` returns the one of a state's stamp and forgets every older
    one. At most ``capacity`` are kept (the oldest dropped first).
    """

    def __init__(self, capacity: int = REFERENCE_CAPACITY) -> None:
        self.capacity = capacity
        self._by_stamp: dict[int, tuple[float, float, float]] = {}
        self._order: deque[int] = deque()
        self._newest = -1

    def __len__(self) -> int:
        return len(self._by_stamp)

    def add(self, stamp_ns: int, q_d: ArrayLike) -> None:
        """Keep ``q_d`` (3 finite angles, else ``ValueError``) for the state of ``stamp_ns``."""
        values = _triple(q_d, "reference angles")
        self._newest = max(self._newest, stamp_ns)
        if stamp_ns not in self._by_stamp:
            self._order.append(stamp_ns)
        self._by_stamp[stamp_ns] = values
        while len(self._order) > self.capacity:
            self._by_stamp.pop(self._order.popleft(), None)

    def has(self, stamp_ns: int) -> bool:
        """Whether the reference of ``stamp_ns`` is here."""
        return stamp_ns in self._by_stamp

    @property
    def newest(self) -> int:
        """The newest stamp ever added (-1 before the first)."""
        return self._newest

    def take(self, stamp_ns: int) -> tuple[float, float, float] | None:
        """The reference of ``stamp_ns`` (None if there is none); older ones are dropped."""
        order = self._order
        while order and order[0] < stamp_ns:
            self._by_stamp.pop(order.popleft(), None)
        return self._by_stamp.get(stamp_ns)


def fading(rgb: tuple[float, float, float], n: int) -> FloatArray:
    """Per-vertex RGBA (n, 4) of a trail: alpha from 0.05 (oldest) to 1 (newest)."""
    out = np.empty((n, 4))
    out[:, :3] = rgb
    out[:, 3] = np.linspace(0.05, 1.0, n) if n > 1 else 1.0
    return out


class Trail:
    """The last ``capacity`` plate positions (oldest first)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = max(int(capacity), 0)
        self._points: deque[FloatArray] = deque(maxlen=max(self.capacity, 1))

    def __len__(self) -> int:
        return len(self._points) if self.capacity else 0

    def push(self, point: FloatArray) -> None:
        if self.capacity:
            self._points.append(np.asarray(point, dtype=float))

    def points(self) -> FloatArray:
        if not len(self):
            return np.zeros((0, 3))
        return np.array(self._points)



@dataclass
class MarkerFrame:
    """The markers of one due sample, and what the node also publishes with them."""

    stamp_ns: int
    markers: list[MarkerSpec]
    pose: RobotPose
    error: FloatArray | None   # e = q_d - q at this sample (rad), if its reference is known
    rmse: FloatArray | None    # running RMSE per joint (rad)


class ScenarioReference:
    """``stamp_ns -> q_d`` of a scenario computed as delta_trajectory does, without its topic.

    Trajectory time is ``stamp - origin`` with ``origin`` the first stamp asked for (the
    trajectory node's rule: the first ``/joint_states`` sample it sees), through
    :meth:`delta_traj.trajectory.JointReference.sample_tuple`, so the angles are the ones
    the trajectory node publishes for that stamp, to the bit, as long as both saw the same
    first sample (the runner makes the simulator wait for this node's reader too). It
    spares the trajectory node one delivery of ``/reference`` per step (docs/visualization.md).

    The path's samples on the ``period_ns`` grid are computed once (a few ms for a
    scenario), so a state costs a list lookup instead of an inverse kinematics (~10-20 µs);
    stamps off the grid are computed as they come, and after the path's end the reference
    is its (constant) last point.
    """

    def __init__(self, reference: Any, period_ns: int) -> None:
        self.reference = reference  # a delta_traj.trajectory.JointReference
        self.period_ns = int(period_ns)
        self.duration_ns = math.ceil(reference.trajectory.duration * NS_PER_S)
        count = self.duration_ns // self.period_ns + 1
        self.table = [reference.sample_tuple(stamp_to_seconds(k * self.period_ns))[0]
                      for k in range(count)]
        self._end: tuple[float, ...] | None = None
        self.origin_ns: int | None = None

    def __call__(self, stamp_ns: int) -> tuple[float, ...]:
        if self.origin_ns is None:
            self.origin_ns = stamp_ns
        since = stamp_ns - self.origin_ns
        k, off = divmod(since, self.period_ns)
        if off == 0 and 0 <= k < len(self.table):
            return self.table[k]
        if since > self.duration_ns:  # past the end: the last point, held (zero velocity)
            if self._end is None:
                self._end = self.reference.sample_tuple(stamp_to_seconds(since))[0]
            return self._end
        return self.reference.sample_tuple(stamp_to_seconds(since))[0]


class DeltaMarkers:
    """Turns the stream of states (and references) into marker frames at ``rate_hz``.

    :meth:`add_reference` and :meth:`add_state` take the messages as they come;
    :meth:`release` then processes the waiting states in order and returns the frames that
    became due. A state waits for the reference of its stamp (the trajectory node publishes
    references ahead, but when it lags, a reference can come after its state) until that
    reference is there, a newer one is (it will never come), or ``hold_s`` of wall time
    passed (no reference stream at all: the markers still flow, without error and RMSE).

    Bad input raises ``ValueError`` at :meth:`add_state` and changes nothing: not three
    finite angles, a stamp not newer than the last state's (stale) or more than
    :data:`MAX_STAMP_JUMP_NS` plus twice the wall time since the last state ahead of it (a
    rogue stamp would otherwise stop every later frame). States whose loops do not close
    are skipped by :meth:`release` and counted in :attr:`rejected`.
    """

    def __init__(self, style: SceneStyle, *, rate_hz: float = 30.0,
                 trail_duration_s: float = 1.0, desired_path: FloatArray | None = None,
                 law: str = "", scenario: str = "", hold_s: float = 0.2,
                 reference_of: Callable[[int], Sequence[float]] | None = None) -> None:
        self.style = style
        self.frames = FrameClock(rate_hz)
        self.trail_clock = FrameClock(TRAIL_RATE_HZ)
        self.trail = Trail(round(trail_duration_s * TRAIL_RATE_HZ))
        self.references = ReferenceBook()
        self.rmse = RunningRmse()
        self.hold_ns = round(hold_s * NS_PER_S)
        #: ``stamp_ns -> q_d`` computed here instead of the references added (then no state
        #: waits): see :class:`ScenarioReference`.
        self.reference_of = reference_of
        self.rejected = 0
        self.last_rejection = ""
        self._waiting: deque[tuple[int, tuple[float, float, float], int]] = deque()
        self._last_stamp: int | None = None
        self._last_wall_ns = 0
        self._trail_pending: list[tuple[float, float, float]] = []
        self.title = " ".join(t for t in (law_title(law) if law else "", scenario) if t)
        self.fixed_markers = self._static_markers(desired_path)
        self.fixed_clock = FrameClock(1.0 / FIXED_EVERY_S)

    # -- input -------------------------------------------------------------------------------
    def add_reference(self, stamp_ns: int, q_d: ArrayLike) -> None:
        """A reference point (``ValueError`` if not three finite angles)."""
        self.references.add(stamp_ns, q_d)

    def add_state(self, stamp_ns: int, q: ArrayLike, now_ns: int) -> None:
        """Queue a measured state taken at wall time ``now_ns`` (monotonic, ns)."""
        angles = _triple(q)
        last = self._last_stamp
        if last is not None:
            if stamp_ns <= last:
                raise ValueError(f"stamp {stamp_ns} ns is not newer than the last state's "
                                 f"({last} ns)")
            limit = last + MAX_STAMP_JUMP_NS + 2 * max(now_ns - self._last_wall_ns, 0)
            if stamp_ns > limit:
                raise ValueError(f"stamp {stamp_ns} ns is too far ahead of the last state's "
                                 f"({last} ns)")
        self._last_stamp = stamp_ns
        self._last_wall_ns = now_ns
        self._waiting.append((stamp_ns, angles, now_ns))

    def release(self, now_ns: int) -> list[MarkerFrame]:
        """Process the states whose reference is settled (see the class); their frames."""
        frames: list[MarkerFrame] = []
        waiting, book = self._waiting, self.references
        while waiting:
            stamp, angles, taken = waiting[0]
            if self.reference_of is None and not (
                    book.has(stamp) or book.newest > stamp or now_ns - taken >= self.hold_ns):
                break
            waiting.popleft()
            try:
                frame = self._process(stamp, angles)
            except KinematicsError as exc:  # the loops do not close at these angles
                self.rejected += 1
                self.last_rejection = f"state stamped {stamp} ns: {exc}"
                continue
            if frame is not None:
                frames.append(frame)
        return frames

    @property
    def waiting(self) -> int:
        """States queued and not yet processed."""
        return len(self._waiting)

    def _process(self, stamp_ns: int, angles: tuple[float, float, float]) -> MarkerFrame | None:
        """Account one state; its frame if it is the first of a new interval.

        Every state with a reference of its stamp adds to the running RMSE; one per 10 ms
        joins the trail (their forward kinematics is done in one call per frame).
        """
        new_frame = self.frames.is_new(stamp_ns)
        # The frame's pose may raise (loops do not close): before anything is changed.
        pose = robot_pose(self.style, angles) if new_frame else None
        q_d = (self.references.take(stamp_ns) if self.reference_of is None
               else self.reference_of(stamp_ns))
        error = None
        if q_d is not None:
            error = (q_d[0] - angles[0], q_d[1] - angles[1], q_d[2] - angles[2])
            self.rmse.add(error)
        if self.trail.capacity and self.trail_clock.due(stamp_ns):
            self._trail_pending.append(angles)
        if pose is None:
            return None
        self.frames.mark(stamp_ns)
        self._flush_trail()
        return MarkerFrame(stamp_ns, self._markers(stamp_ns, pose), pose,
                           None if error is None else np.array(error), self.rmse.value)

    def _flush_trail(self) -> None:
        """Plate positions of the pending trail samples (one vectorised forward kinematics;
        samples whose loops do not close are left out)."""
        pending, self._trail_pending = self._trail_pending, []
        if not pending:
            return
        g = self.style.geometry
        try:
            plates = g.task_to_base(forward(g, np.array(pending)))
        except KinematicsError:
            good = []
            for angles in pending:
                try:
                    good.append(g.task_to_base(forward(g, angles)))
                except KinematicsError:
                    continue
            plates = np.array(good).reshape(-1, 3)
        for plate in plates:
            self.trail.push(plate)

    # -- output ------------------------------------------------------------------------------
    def _static_markers(self, desired_path: FloatArray | None) -> list[MarkerSpec]:
        base = self.style.base_triangle
        static = [MarkerSpec("base", MarkerKind.LINE_STRIP, GREY, (0.006, 0.0, 0.0),
                             points=np.vstack([base, base[:1]]))]
        if desired_path is not None and len(desired_path) >= 2:
            static.append(MarkerSpec("desired_path", MarkerKind.LINE_STRIP, RED,
                                     (0.003, 0.0, 0.0), points=np.asarray(desired_path)))
        return static

    def _text(self, stamp_ns: int) -> str:
        rmse = self.rmse.value
        shown = "-" if rmse is None else "  ".join(f"{1e3 * v:.3f}" for v in rmse)
        lines = [self.title] if self.title else []
        lines += [f"t = {stamp_ns / NS_PER_S:.3f} s", f"RMSE [mrad]  {shown}"]
        return "\n".join(lines)

    def _markers(self, stamp_ns: int, pose: RobotPose) -> list[MarkerSpec]:
        s = self.style
        g = s.geometry
        arms = np.stack([pose.shoulders, pose.elbows], axis=1).reshape(-1, 3)
        rods = pose.rods.reshape(-1, 3)
        plate_outline = np.vstack([pose.plate_triangle, pose.plate_triangle[:1]])
        joints = np.vstack([pose.shoulders, pose.elbows])
        plate_diameter = 2.4 * g.plate_radius  # the URDF's plate visual (1.2 r)
        fixed = self.fixed_markers if self.fixed_clock.due(stamp_ns) else []
        markers = [
            *fixed,
            MarkerSpec("upper_arms", MarkerKind.LINE_LIST, ORANGE, (s.upper_arm_width, 0, 0),
                       points=arms),
            MarkerSpec("forearms", MarkerKind.LINE_LIST, BLUE, (s.forearm_width, 0, 0),
                       points=rods),
            MarkerSpec("joints", MarkerKind.SPHERE_LIST, DARK, (0.02, 0.02, 0.02),
                       points=joints),
            MarkerSpec("plate", MarkerKind.CYLINDER, GREEN,
                       (plate_diameter, plate_diameter, s.plate_thickness),
                       position=(float(pose.plate[0]), float(pose.plate[1]),
                                 float(pose.plate[2]))),
            MarkerSpec("plate", MarkerKind.LINE_STRIP, GREEN, (0.004, 0, 0),
                       points=plate_outline, id=1),
        ]
        if len(self.trail) >= 1:  # the stored samples, then the plate now
            points = np.vstack([self.trail.points(), pose.plate])
            markers.append(MarkerSpec("trail", MarkerKind.LINE_STRIP, GOLD, (0.004, 0, 0),
                                      points=points, colors=fading(GOLD[:3], len(points))))
        markers.append(MarkerSpec("info", MarkerKind.TEXT_VIEW_FACING, WHITE,
                                  (0.0, 0.0, 0.025), position=(0.0, 0.0, 0.12),
                                  text=self._text(stamp_ns)))
        return markers


def plate_task_position(style: SceneStyle, pose: RobotPose) -> FloatArray:
    """The plate centre of ``pose`` in the task frame (that of ``/platform_pose``)."""
    return style.geometry.base_to_task(pose.plate)


__all__ = [
    "DeltaMarkers",
    "FrameClock",
    "KinematicsError",
    "MarkerFrame",
    "MarkerKind",
    "MarkerSpec",
    "ReferenceBook",
    "RobotPose",
    "RunningRmse",
    "ScenarioReference",
    "SceneStyle",
    "Trail",
    "planned_path",
    "plate_task_position",
    "robot_pose",
    "side_triangle",
    "thin_polyline",
]
