"""``config/robot.yaml`` parsed once, at the edge, into one typed and validated value.

Every consumer (kinematics, PyBullet model, actuators, encoder, disturbances, the CAN
bridge, the studies, the nodes) takes a :class:`RobotConfig`; none of them walks the raw
YAML mapping. Each section is a frozen dataclass whose fields say their unit and valid
range (the ``metadata`` of each field holds them, so the checks and the documentation are
one table). A bad value, a missing key or an unknown key raises :class:`RobotConfigError`,
which names the dotted key (``gear.ratio``).

Entry points that take a robot description accept either a :class:`RobotConfig` or a plain
mapping shaped like the YAML (:func:`as_robot_config` parses it on entry), so a script that
loads the YAML with :func:`delta_common.config.load_robot`, changes one key and passes the
dict in keeps working. :meth:`RobotConfig.with_overrides` does the same with dotted keys.

Keys absent from the file take the defaults below; every default reproduces the plant of
the first release (an ideal, rigid, undelayed actuator). No rclpy, no NumPy here.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

from delta_common.config import ConfigError, config_path, load_yaml

_REQUIRED: Any = dataclasses.MISSING


class RobotConfigError(ConfigError):
    """A robot configuration value is missing, unknown, or out of range.

    ``key`` is the dotted name of the offending key (``"motor.resistance"``).
    """

    def __init__(self, key: str, problem: str, source: str | None = None) -> None:
        self.key = key
        self.problem = problem
        where = f"robot config {source}" if source else "robot config"
        super().__init__(f"{where}: {key}: {problem}")


def _spec(doc: str, *, unit: str = "", default: Any = _REQUIRED, kind: str = "float",
          minimum: float | None = None, exclusive_minimum: bool = False,
          maximum: float | None = None, nullable: bool = False,
          choices: tuple[str, ...] = (), length: int = 0) -> Any:
    """A config field: its doc, unit, range and default in one place (see ``_value``)."""
    meta = {"doc": doc, "unit": unit, "kind": kind, "minimum": minimum,
            "exclusive_minimum": exclusive_minimum, "maximum": maximum,
            "nullable": nullable, "choices": choices, "length": length}
    if default is _REQUIRED:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def _section(cls: type, doc: str) -> dict[str, Any]:
    """Metadata of a field that holds a whole section (dataclass ``cls``)."""
    return {"doc": doc, "unit": "", "kind": "section", "type": cls}


# --------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class GeometryConfig:
    """Dimensions of the Delta robot (``geometry``)."""

    base_radius: float = _spec("shoulder joint axis to base centre", unit="m", minimum=0.0,
                               exclusive_minimum=True)
    plate_radius: float = _spec("forearm attachment to plate centre", unit="m", minimum=0.0,
                                exclusive_minimum=True)
    upper_arm: float = _spec("upper arm length L_a", unit="m", minimum=0.0,
                             exclusive_minimum=True)
    forearm: float = _spec("forearm length L_b", unit="m", minimum=0.0, exclusive_minimum=True)
    parallelogram_width: float | None = _spec(
        "spacing of the two forearm rods (the model lumps them into one rod)", unit="m",
        default=None, minimum=0.0, exclusive_minimum=True, nullable=True)
    arm_angles_deg: tuple[float, ...] = _spec("azimuth of each arm about the base z axis",
                                              unit="deg", kind="floats", length=3,
                                              default=(0.0, 120.0, 240.0))
    task_frame_z: float = _spec("z of the paper's task frame origin in the base frame",
                                unit="m", default=0.0)


@dataclass(frozen=True, kw_only=True)
class MassesConfig:
    """Link masses (``masses``)."""

    plate: float = _spec("plate m_n", unit="kg", minimum=0.0, exclusive_minimum=True)
    upper_arm: float = _spec("each upper arm m_br", unit="kg", minimum=0.0,
                             exclusive_minimum=True)
    forearm: float = _spec("each forearm, both rods together, m_ab", unit="kg", minimum=0.0,
                           exclusive_minimum=True)
    elbow: float = _spec("each elbow m_c", unit="kg", minimum=0.0)


@dataclass(frozen=True, kw_only=True)
class MotorConfig:
    """Brushed DC motor and its drive (``motor``), motor side."""

    torque_constant: float = _spec("K_t (= back-EMF constant K_e in V s/rad)", unit="N m/A",
                                   minimum=0.0, exclusive_minimum=True)
    resistance: float = _spec("winding resistance R", unit="ohm", minimum=0.0,
                              exclusive_minimum=True)
    inductance: float = _spec("winding inductance L", unit="H", minimum=0.0)
    rotor_inertia: float = _spec("rotor inertia J_m", unit="kg m^2", minimum=0.0)
    supply_voltage: float = _spec("drive bus voltage V_s", unit="V", minimum=0.0,
                                  exclusive_minimum=True)
    rated_torque: float = _spec("continuous torque (CiA 402 0x6076)", unit="N m",
                                minimum=0.0, exclusive_minimum=True)
    peak_current: float = _spec("drive peak current limit", unit="A", minimum=0.0,
                                exclusive_minimum=True)
    current_loop_bandwidth_hz: float | None = _spec(
        "drive current loop as a first-order lag of this bandwidth (null: ideal)", unit="Hz",
        default=None, minimum=0.0, exclusive_minimum=True, nullable=True)
    torque_ripple: float = _spec("commutation ripple, fraction of the motor torque",
                                 default=0.0, minimum=0.0, maximum=0.5)
    ripple_periods_per_rev: int = _spec("ripple periods per motor revolution", kind="int",
                                        default=0, minimum=0)

    def __post_init__(self) -> None:
        if self.torque_ripple > 0.0 and self.ripple_periods_per_rev < 1:
            raise RobotConfigError("motor.ripple_periods_per_rev",
                                   f"must be >= 1 with motor.torque_ripple "
                                   f"{self.torque_ripple}, got {self.ripple_periods_per_rev}")


@dataclass(frozen=True, kw_only=True)
class GearConfig:
    """Reduction between motor and upper arm (``gear``)."""

    ratio: float = _spec("N: motor turns per joint turn", minimum=0.0, exclusive_minimum=True)
    efficiency: float = _spec("eta, the same in both directions", minimum=0.0,
                              exclusive_minimum=True, maximum=1.0)
    gear_inertia: float = _spec("gear inertia J_g, motor side", unit="kg m^2", minimum=0.0)
    stiffness: float | None = _spec("torsional stiffness at the joint (null: rigid gear)",
                                    unit="N m/rad", default=None, minimum=0.0,
                                    exclusive_minimum=True, nullable=True)
    damping: float = _spec("torsional damping at the joint, in contact", unit="N m s/rad",
                           default=0.0, minimum=0.0)
    backlash_deg: float = _spec("total play at the joint (0: none)", unit="deg", default=0.0,
                                minimum=0.0, maximum=10.0)

    def __post_init__(self) -> None:
        if self.stiffness is None:
            for name in ("backlash_deg", "damping"):
                if getattr(self, name) > 0.0:
                    raise RobotConfigError(f"gear.{name}", "needs gear.stiffness (the "
                                           "two-mass gear); null means a rigid gear")


@dataclass(frozen=True, kw_only=True)
class FrictionConfig:
    """Joint-side friction (``friction``): ``F_c tanh(qd / v_s) + b qd``."""

    coulomb: float = _spec("Coulomb torque F_c", unit="N m", minimum=0.0)
    viscous: float = _spec("viscous coefficient b", unit="N m s/rad", minimum=0.0)
    smoothing_velocity: float = _spec("v_s of the tanh smoothing", unit="rad/s", minimum=0.0,
                                      exclusive_minimum=True)
    static: float | None = _spec("breakaway (static) torque F_s of the Stribeck curve "
                                 "(null: Coulomb only)", unit="N m", default=None,
                                 minimum=0.0, nullable=True)
    stribeck_velocity: float | None = _spec("v_st of exp(-(qd / v_st)^2)", unit="rad/s",
                                            default=None, minimum=0.0,
                                            exclusive_minimum=True, nullable=True)

    def __post_init__(self) -> None:
        if (self.static is None) != (self.stribeck_velocity is None):
            raise RobotConfigError("friction.stribeck_velocity" if self.static is not None
                                   else "friction.static",
                                   "friction.static and friction.stribeck_velocity go "
                                   "together (both null: Coulomb + viscous)")
        if self.static is not None and self.static < self.coulomb:
            raise RobotConfigError("friction.static", f"must be >= friction.coulomb "
                                   f"({self.coulomb}), got {self.static}")


@dataclass(frozen=True, kw_only=True)
class EncoderConfig:
    """Incremental encoder on the motor shaft (``encoder``)."""

    counts_per_rev: int = _spec("counts per motor turn (quadrature)", kind="int", minimum=1)
    noise_std_counts: float = _spec("Gaussian noise on the count, before rounding",
                                    unit="counts", default=0.0, minimum=0.0)
    delay_steps: int = _spec("sensor latency: the state of step k reports the count of step "
                             "k - d", unit="steps", kind="int", default=0, minimum=0)


@dataclass(frozen=True, kw_only=True)
class JointLimitsConfig:
    """Range of the upper-arm angle q (below the horizontal) and speed (``joint_limits``)."""

    lower: float = _spec("lowest q", unit="rad")
    upper: float = _spec("highest q", unit="rad")
    max_velocity: float = _spec("speed beyond which the plant goes to its safe state",
                                unit="rad/s", minimum=0.0, exclusive_minimum=True)


@dataclass(frozen=True, kw_only=True)
class LinksConfig:
    """Shapes that set the link inertias of the PyBullet model (``links``)."""

    upper_arm_tube_radius: float = _spec("thin-walled tube, axial inertia m r^2", unit="m",
                                         minimum=0.0, exclusive_minimum=True)
    forearm_rod_radius: float = _spec("forearm rod, spin inertia m r^2 / 2", unit="m",
                                      minimum=0.0, exclusive_minimum=True)
    plate_disc_radius: float = _spec("plate as a uniform disc", unit="m", minimum=0.0,
                                     exclusive_minimum=True)


@dataclass(frozen=True, kw_only=True)
class SimulationConfig:
    """PyBullet settings of delta_sim (``simulation``; docs/plant.md says why)."""

    solver_iterations: int = _spec("numSolverIterations cap", kind="int", default=100,
                                   minimum=1)
    solver_residual_threshold: float = _spec("PGS stops below this residual", default=1.0e-12,
                                             minimum=0.0)
    erp: float = _spec("Baumgarte factor of the loop closures", default=0.8, minimum=0.0,
                       maximum=1.0)
    constraint_max_force: float = _spec("cap of each closure impulse / h", unit="N",
                                        default=1.0e4, minimum=0.0, exclusive_minimum=True)
    massless_link_mass: float = _spec("U-joint cross and plate sliders", unit="kg",
                                      minimum=0.0, exclusive_minimum=True)
    max_joint_velocity: float = _spec("PyBullet's internal clamp", unit="rad/s or m/s",
                                      default=1000.0, minimum=0.0, exclusive_minimum=True)
    closure_fault_tolerance: float = _spec("| |E_i P_i| - L_b | beyond this is a fault",
                                           unit="m", default=0.002, minimum=0.0,
                                           exclusive_minimum=True)
    substeps: int = _spec("physics steps per control step, the torque command held (ZOH)",
                          kind="int", default=1, minimum=1)


@dataclass(frozen=True, kw_only=True)
class ActuationConfig:
    """Transport of the command to the drive (``actuation``)."""

    command_delay_steps: int = _spec("the command stamped k is applied from step k + d (1: a "
                                     "CiA 402 RPDO latched at the next SYNC)", unit="steps",
                                     kind="int", default=0, minimum=0)


_FORCE_KINDS = ("none", "step", "sine")


@dataclass(frozen=True, kw_only=True)
class ForceConfig:
    """External force on the plate, task-frame axes (``disturbances.force``)."""

    kind: str = _spec("none | step | sine", kind="str", default="none", choices=_FORCE_KINDS)
    start_time: float = _spec("force starts", unit="s", default=0.0, minimum=0.0)
    end_time: float | None = _spec("force ends (null: never)", unit="s", default=None,
                                   minimum=0.0, nullable=True)
    vector: tuple[float, ...] = _spec("force (sine: amplitude)", unit="N", kind="floats",
                                      length=3, default=(0.0, 0.0, 0.0))
    frequency: float = _spec("sine only", unit="Hz", default=0.0, minimum=0.0)


@dataclass(frozen=True, kw_only=True)
class DisturbancesConfig:
    """Payload and external force (``disturbances``; a run may override them)."""

    payload_mass: float = _spec("mass carried by the plate", unit="kg", default=0.0,
                                minimum=0.0)
    payload_time: float = _spec("time the payload is picked up", unit="s", default=0.0,
                                minimum=0.0)
    force: ForceConfig = field(default_factory=ForceConfig,
                               metadata=_section(ForceConfig, "external force on the plate"))

    def merged(self, override: DisturbancesConfig | Mapping[str, Any] | None
               ) -> DisturbancesConfig:
        """These disturbances with ``override`` (same keys, ``force`` merged key by key)."""
        if override is None:
            return self
        if isinstance(override, DisturbancesConfig):
            return override
        if not isinstance(override, Mapping):
            raise RobotConfigError("disturbances", f"must be a mapping, got {override!r}")
        merged = _to_mapping(self)
        for key, value in override.items():
            if key == "force" and isinstance(value, Mapping):
                merged["force"] = {**merged["force"], **value}
            else:
                merged[key] = value
        return _parse(DisturbancesConfig, merged, "disturbances")


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    """The whole robot description: one field per section of ``config/robot.yaml``."""

    geometry: GeometryConfig = field(metadata=_section(GeometryConfig, "dimensions"))
    masses: MassesConfig = field(metadata=_section(MassesConfig, "link masses"))
    motor: MotorConfig = field(metadata=_section(MotorConfig, "motor and drive"))
    gear: GearConfig = field(metadata=_section(GearConfig, "reduction"))
    friction: FrictionConfig = field(metadata=_section(FrictionConfig, "joint friction"))
    encoder: EncoderConfig = field(metadata=_section(EncoderConfig, "motor-shaft encoder"))
    joint_limits: JointLimitsConfig = field(metadata=_section(JointLimitsConfig, "joint range"))
    sampling_period: float = _spec("control and physics step h", unit="s", minimum=0.0,
                                   exclusive_minimum=True)
    gravity: float = _spec("gravity along -z", unit="m/s^2", default=9.81, minimum=0.0)
    links: LinksConfig = field(metadata=_section(LinksConfig, "link shapes"))
    simulation: SimulationConfig = field(metadata=_section(SimulationConfig, "PyBullet settings"))
    disturbances: DisturbancesConfig = field(
        default_factory=DisturbancesConfig,
        metadata=_section(DisturbancesConfig, "payload and force"))
    actuation: ActuationConfig = field(
        default_factory=ActuationConfig,
        metadata=_section(ActuationConfig, "command transport"))

    def __post_init__(self) -> None:
        limits = self.joint_limits
        if not limits.lower < limits.upper:
            raise RobotConfigError("joint_limits.lower", f"must be below joint_limits.upper "
                                   f"({limits.upper}), got {limits.lower}")

    # ---- construction --------------------------------------------------------------

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str | None = None) -> RobotConfig:
        """Parse a mapping shaped like ``robot.yaml``; :class:`RobotConfigError` on a bad key.

        ``source`` (a file name) only goes into the error message.
        """
        try:
            return _parse(cls, data, "")
        except RobotConfigError as exc:
            if source is None:
                raise
            raise RobotConfigError(exc.key, exc.problem, source) from None

    @classmethod
    def load(cls, path: str | os.PathLike[str] | None = None) -> RobotConfig:
        """Read and parse ``path`` (default: the shipped ``config/robot.yaml``)."""
        path = path or config_path("robot")
        return cls.from_mapping(load_yaml(path), source=str(path))

    def to_mapping(self) -> dict[str, Any]:
        """A plain mapping shaped like ``robot.yaml`` (lists, not tuples): YAML-ready."""
        return _to_mapping(self)

    def with_overrides(self, overrides: Mapping[str, Any]) -> RobotConfig:
        """A copy with dotted keys changed (``{"encoder.counts_per_rev": 1024}``), checked."""
        data = self.to_mapping()
        for dotted, value in overrides.items():
            node: Any = data
            *parents, leaf = str(dotted).split(".")
            for i, key in enumerate(parents):
                if not isinstance(node.get(key), dict):
                    raise RobotConfigError(".".join(parents[:i + 1]),
                                           f"is not a section (override {dotted!r})")
                node = node[key]
            if leaf not in node:
                raise RobotConfigError(str(dotted), "unknown key")
            node[leaf] = copy.deepcopy(value)
        return RobotConfig.from_mapping(data)

    # ---- derived numbers used in several places --------------------------------------

    @property
    def period_ns(self) -> int:
        """The sampling period in integer nanoseconds (delta_common.timebase)."""
        return round(self.sampling_period * 1_000_000_000)

    @property
    def drive_torque_limit(self) -> float:
        """Largest joint torque command the drive passes on, ``N K_t i_peak`` (N m)."""
        return self.gear.ratio * self.motor.torque_constant * self.motor.peak_current


def as_robot_config(robot: RobotConfig | Mapping[str, Any] | None = None) -> RobotConfig:
    """``robot`` as a :class:`RobotConfig`: parsed if it is a mapping, the shipped
    ``config/robot.yaml`` if it is None."""
    if isinstance(robot, RobotConfig):
        return robot
    if robot is None:
        return RobotConfig.load()
    if isinstance(robot, Mapping):
        return RobotConfig.from_mapping(robot)
    raise TypeError(f"a robot config is a RobotConfig or a mapping, not {type(robot).__name__}")


def load_robot_config(path: str | os.PathLike[str] | None = None) -> RobotConfig:
    """The parsed robot description (``config/robot.yaml`` unless ``path`` is given)."""
    return RobotConfig.load(path)


def field_docs(cls: type = RobotConfig, prefix: str = "") -> list[tuple[str, str, str]]:
    """``(dotted key, unit, description)`` of every key, sections expanded (for docs)."""
    rows: list[tuple[str, str, str]] = []
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        if f.metadata["kind"] == "section":
            rows += field_docs(f.metadata["type"], key + ".")
        else:
            rows.append((key, f.metadata["unit"], f.metadata["doc"]))
    return rows


# --------------------------------------------------------------------------------------
# The parser behind every section
# --------------------------------------------------------------------------------------

_T = TypeVar("_T")


def _parse(cls: type[_T], raw: Any, where: str) -> _T:
    if raw is None:
        raw = {}
    if not isinstance(raw, Mapping):
        raise RobotConfigError(where or "(top level)", f"must be a mapping, got {raw!r}")
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    names = {f.name for f in fields}
    unknown = sorted(str(k) for k in raw if k not in names)
    if unknown:
        raise RobotConfigError(f"{where}.{unknown[0]}" if where else unknown[0],
                               f"unknown key (valid: {', '.join(sorted(names))})")
    values: dict[str, Any] = {}
    for f in fields:
        key = f"{where}.{f.name}" if where else f.name
        meta = f.metadata
        if meta["kind"] == "section":
            if f.name not in raw and f.default_factory is dataclasses.MISSING:
                # Parse an empty section so the first missing key of it is named.
                values[f.name] = _parse(meta["type"], {}, key)
            else:
                values[f.name] = _parse(meta["type"], raw.get(f.name), key)
            continue
        if f.name not in raw:
            if f.default is dataclasses.MISSING:
                raise RobotConfigError(key, "missing")
            values[f.name] = f.default
            continue
        values[f.name] = _value(raw[f.name], key, meta)
    return cls(**values)


def finite_number(value: Any, key: str,
                  error: Callable[[str, str], Exception] = RobotConfigError) -> float:
    """``value`` as a finite float (a bool is no number), else ``error(key, problem)``
    ("must be a number, got …" or "must be finite, got …"); the controller's parameters
    are checked the same way, with their own error type."""
    if isinstance(value, bool):
        raise error(key, f"must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise error(key, f"must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise error(key, f"must be finite, got {value!r}")
    return number


def _check_range(number: float, key: str, meta: Mapping[str, Any]) -> None:
    low, high = meta["minimum"], meta["maximum"]
    if low is not None:
        if meta["exclusive_minimum"] and not number > low:
            raise RobotConfigError(key, f"must be > {low:g}, got {number!r}")
        if not meta["exclusive_minimum"] and not number >= low:
            raise RobotConfigError(key, f"must be >= {low:g}, got {number!r}")
    if high is not None and not number <= high:
        raise RobotConfigError(key, f"must be <= {high:g}, got {number!r}")


def _value(value: Any, key: str, meta: Mapping[str, Any]) -> Any:
    kind = meta["kind"]
    if value is None:
        if meta["nullable"]:
            return None
        raise RobotConfigError(key, "must not be null")
    if kind == "float":
        number = finite_number(value, key)
        _check_range(number, key, meta)
        return number
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise RobotConfigError(key, f"must be an integer, got {value!r}")
        _check_range(value, key, meta)
        return int(value)
    if kind == "str":
        text = str(value)
        if meta["choices"] and text not in meta["choices"]:
            raise RobotConfigError(key, f"must be one of {', '.join(meta['choices'])}, "
                                   f"got {value!r}")
        return text
    if kind == "floats":
        if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
            raise RobotConfigError(key, f"must be a list of {meta['length']} numbers, "
                                   f"got {value!r}")
        if meta["length"] and len(value) != meta["length"]:
            raise RobotConfigError(key, f"must hold {meta['length']} numbers, got {value!r}")
        numbers = tuple(finite_number(v, f"{key}[{i}]") for i, v in enumerate(value))
        for i, number in enumerate(numbers):
            _check_range(number, f"{key}[{i}]", meta)
        return numbers
    raise AssertionError(f"unknown field kind {kind!r}")  # pragma: no cover


def _to_mapping(section: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in dataclasses.fields(section):
        value = getattr(section, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = _to_mapping(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        else:
            out[f.name] = value
    return out
