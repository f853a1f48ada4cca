"""The three time-delay control laws: TDCFOS, TDCIOS and conventional TDC (pure NumPy).

All three share the time-delay estimation of eq. 5 and the torque of eq. 27
(``τ = τ_{t-L} - M̄ q̈_{t-L} + M̄ u``, see :mod:`delta_control.tde`) and differ in the
desired acceleration ``u`` (``e = q_d - q``, READING-NOTES.md):

* TDCFOS (eqs. 26-28): ``s = k_d e + D^{1-λ} e``, ``u = q̈_d + k_d D^{1+λ} e + k_p sign(s)``,
  both GL derivatives (eqs. 24-25) from one history of ``e``
  (:class:`delta_control.fractional.StreamingGL`);
* TDCIOS (eq. 29, corrected): ``s = ė + k_d e``, ``u = q̈_d + k_d ė + k_p sign(s)`` — the
  paper prints ``k_d e`` in ``u``, which does not give ``ṡ = H - k_p sign(s)``;
* TDC (eq. 8, corrected): ``u = q̈_d + k_d ė + k_p e`` — the paper prints ``k_p q_t`` and
  ``q̈_{t-L}`` in place of ``q̈_d``. It has its own gains ``tdc_k_d``, ``tdc_k_p``
  (Table 2's ``k_p`` is a switching gain, not a proportional one).

The controller sees only the measured (quantised) positions, its own past torques and the
reference ``q_d, q̇_d, q̈_d``. How TDCIOS and TDC form ``ė`` (eq. 7) is the parameter
``edot_source`` (:data:`EDOT_SOURCES`):

* ``sampled_error`` (default): ``ė_k = (e_k - e_{k-1}) / h``, the backward difference of the
  sampled error. It is the GL operator of order 1 (eq. 24 with ``c_0 = 1, c_1 = -1``), the
  same discrete derivative TDCFOS applies through ``D^{1∓λ}``, so TDCIOS is exactly the
  ``λ → 0`` limit of TDCFOS and the two laws differ only in the fractional order;
* ``reference_velocity``: eq. 7 read literally, ``ė = q̇_d - q̇`` with the analytic ``q̇_d``
  and the backward difference ``q̇ = (q_k - q_{k-1}) / h``. That ``q̇`` lags half a sample
  behind ``q̇_d``; through the TDE's integral action this becomes a position bias of about
  ``(h/2) q̇_d`` (docs/control.md). The first wave's results used this form.

What eq. 5 takes as ``τ_{t-L}`` is ``tde_torque`` (:data:`TORQUE_SOURCES`): ``applied``
(default) the torque applied during the last period (the plant's report, passed as
``tau_applied``, else the last command sent, zero past ``command_timeout``) plus the part
of the law's torque that was not delivered, carried up to ``tde_carry · torque_limit``,
and commands clipped to ``torque_limit``; ``commanded`` the law's own last torque (the
paper's literal form, unclipped). Without saturation, late commands or missed samples the
two are the same numbers (:mod:`delta_control.tde`).

Samples carry stamps: :meth:`ControlLaw.step` (answer a sample) and
:meth:`ControlLaw.observe` (only record it: a state the node will not answer) take them in
stamp order; a gap of more than one period is filled on the straight line in every history
(positions, the error of ``ė``, the GL history) and the TDE holds ``N̂`` for the two samples
whose second difference spans the gap (docs/control.md says why).

Public API (other packages code against these names)::

    params = ControllerParams.from_ros_params_file(path=None)   # config/controller.yaml
    params = ControllerParams(k_p=10.0)                          # others from the file
    law = make_law("tdcfos", params)                             # | "tdcios" | "tdc"
    law.reset(q0)
    tau = law.step(q_meas, q_d, qd_d, qdd_d)                     # one sample, (3,) N·m
    tau = law.step(q, q_d, qd_d, qdd_d, tau_applied=effort, stamp_ns=stamp)
    law.observe(q, q_d, qd_d, qdd_d, tau_applied=effort, stamp_ns=stamp)  # no answer
    law.diagnostics                                              # (9,) [s, N̂, u]

No rclpy import here.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from abc import ABC, abstractmethod
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from delta_common import config as shared_config
from delta_common import robot_config
from delta_control.fractional import StreamingGL
from delta_control.tde import TORQUE_SOURCES, TimeDelayEstimator

__all__ = [
    "DIAGNOSTIC_NAMES",
    "EDOT_SOURCES",
    "JOINTS",
    "LAW_NAMES",
    "NODE_NAME",
    "TORQUE_SOURCES",
    "ControlLaw",
    "ControllerInputError",
    "ControllerParameterError",
    "ControllerParams",
    "LawDiagnostics",
    "TDCFOSLaw",
    "TDCIOSLaw",
    "TDCLaw",
    "make_law",
]

JOINTS = 3
Vector = NDArray[np.float64]
NODE_NAME = "delta_controller"
"""Node name whose ``ros__parameters`` hold the controller settings in controller.yaml."""

DIAGNOSTIC_NAMES: tuple[str, ...] = tuple(
    f"{quantity}_{joint}" for quantity in ("s", "n_hat", "u") for joint in (1, 2, 3)
)
"""Layout of :attr:`ControlLaw.diagnostics`: s_1..3, n_hat_1..3, u_1..3."""


EDOT_SOURCES: tuple[str, ...] = ("sampled_error", "reference_velocity")
"""Valid values of ``edot_source``: how TDCIOS and TDC form ``ė`` (see the module doc)."""


class ControllerParameterError(ValueError):
    """A controller parameter is missing, of the wrong type or out of range."""

    def __init__(self, parameter: str, message: str) -> None:
        super().__init__(f"controller parameter '{parameter}': {message}")
        self.parameter = parameter


class ControllerInputError(ValueError):
    """A control step got a badly shaped or non-finite input (or produced NaN/inf)."""


_VECTOR_FIELDS = ("k_d", "k_p", "m_bar", "tdc_k_d", "tdc_k_p", "torque_limit")


@functools.lru_cache(maxsize=8)
def _file_parameters(path: str) -> dict[str, Any]:
    try:
        return shared_config.load_ros_parameters(path, NODE_NAME)
    except shared_config.ConfigError as exc:
        raise ControllerParameterError("<file>", str(exc)) from None


def _default_file() -> str:
    return str(shared_config.config_path("controller"))


def _positive_vector(name: str, value: Any) -> NDArray[np.float64]:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ControllerParameterError(name, f"must be numbers, got {value!r}") from None
    if array.ndim == 0:
        array = np.full(JOINTS, float(array))
    if array.shape != (JOINTS,):
        raise ControllerParameterError(
            name, f"must be a scalar or {JOINTS} values (one per joint), got {value!r}"
        )
    if not np.all(np.isfinite(array)):
        raise ControllerParameterError(name, f"must be finite, got {value!r}")
    if not np.all(array > 0.0):
        raise ControllerParameterError(name, f"must be > 0 on every joint, got {value!r}")
    array.flags.writeable = False
    return array


def _real(name: str, value: Any) -> float:
    return robot_config.finite_number(value, name, ControllerParameterError)


@dataclasses.dataclass(frozen=True, eq=False)
class ControllerParams:
    """Validated controller settings; every field left out comes from config/controller.yaml.

    Field names are the ROS parameter names of the controller node. Per-joint gains accept a
    scalar (same on every joint) or three values and are stored as read-only ``(3,)`` arrays.

    Attributes:
        law: default law of the node, one of :data:`LAW_NAMES`.
        k_d: surface/derivative gain of TDCFOS and TDCIOS [paper Table 2], 1/s.
        k_p: switching gain of TDCFOS and TDCIOS [paper Table 2], rad/s².
        m_bar: diagonal of the constant inertia estimate M̄ [paper Table 2], kg·m².
        lambda_order: fractional order λ of TDCFOS, 0 < λ < 1 [paper Table 2].
        gl_memory: GL short memory N (past samples in eq. 24), integer >= 1.
        sampling_period: h = L, seconds.
        tdc_k_d: derivative gain of the TDC baseline (eq. 8), 1/s.
        tdc_k_p: proportional gain of the TDC baseline (eq. 8), 1/s².
        edot_source: how TDCIOS and TDC form ``ė`` (eq. 7), one of :data:`EDOT_SOURCES`;
            TDCFOS ignores it (its GL operators always differentiate the sampled ``e``).
        tde_torque: ``τ_{t-L}`` of eq. 5, one of :data:`TORQUE_SOURCES`.
        torque_limit: drive torque limit per joint, N·m, for ``τ_{t-L}`` when the plant
            reports no torque; default robot.yaml's drive limit
            (:attr:`delta_common.robot_config.RobotConfig.drive_torque_limit`).
        command_timeout: s, the plant's command watchdog: a period that starts more than
            this after the last command is taken as zero torque (same fallback).
        tde_carry: the undelivered part of the law's torque carried into ``τ_{t-L}`` is
            clipped to ``tde_carry · torque_limit`` (>= 0; 0: the applied torque alone).

    Raises:
        ControllerParameterError: naming the first bad parameter.
    """

    law: str | None = None
    k_d: Any = None
    k_p: Any = None
    m_bar: Any = None
    lambda_order: Any = None
    gl_memory: Any = None
    sampling_period: Any = None
    tdc_k_d: Any = None
    tdc_k_p: Any = None
    edot_source: str | None = None
    tde_torque: str | None = None
    torque_limit: Any = None
    command_timeout: Any = None
    tde_carry: Any = None

    FIELD_NAMES: ClassVar[tuple[str, ...]] = (
        "law",
        "k_d",
        "k_p",
        "m_bar",
        "lambda_order",
        "gl_memory",
        "sampling_period",
        "tdc_k_d",
        "tdc_k_p",
        "edot_source",
        "tde_torque",
        "torque_limit",
        "command_timeout",
        "tde_carry",
    )
    #: The fields a running controller takes (a parameter set switches the law): all but
    #: the plant's sampling period, torque limit and command watchdog.
    RUN_TIME_FIELDS: ClassVar[tuple[str, ...]] = tuple(
        name for name in FIELD_NAMES
        if name not in ("sampling_period", "torque_limit", "command_timeout"))

    def __post_init__(self) -> None:
        missing = [name for name in self.FIELD_NAMES if getattr(self, name) is None]
        if missing:
            defaults = _file_parameters(_default_file())
            for name in missing:
                if name == "torque_limit" and name not in defaults:
                    limit = robot_config.as_robot_config().drive_torque_limit
                    object.__setattr__(self, name, [limit] * JOINTS)
                    continue
                if name not in defaults:
                    raise ControllerParameterError(
                        name, f"not given and missing from {_default_file()}"
                    )
                object.__setattr__(self, name, defaults[name])
        set_field = functools.partial(object.__setattr__, self)
        law = self.law
        if not isinstance(law, str) or law.strip().lower() not in LAW_NAMES:
            raise ControllerParameterError(
                "law", f"must be one of {', '.join(LAW_NAMES)}, got {law!r}"
            )
        set_field("law", law.strip().lower())
        source = self.edot_source
        if not isinstance(source, str) or source.strip().lower() not in EDOT_SOURCES:
            raise ControllerParameterError(
                "edot_source", f"must be one of {', '.join(EDOT_SOURCES)}, got {source!r}"
            )
        set_field("edot_source", source.strip().lower())
        torque = self.tde_torque
        if not isinstance(torque, str) or torque.strip().lower() not in TORQUE_SOURCES:
            raise ControllerParameterError(
                "tde_torque", f"must be one of {', '.join(TORQUE_SOURCES)}, got {torque!r}"
            )
        set_field("tde_torque", torque.strip().lower())
        timeout = _real("command_timeout", self.command_timeout)
        if timeout <= 0.0:
            raise ControllerParameterError("command_timeout", f"must be > 0, got {timeout}")
        set_field("command_timeout", timeout)
        carry = _real("tde_carry", self.tde_carry)
        if carry < 0.0:
            raise ControllerParameterError("tde_carry", f"must be >= 0, got {carry}")
        set_field("tde_carry", carry)
        for name in _VECTOR_FIELDS:
            set_field(name, _positive_vector(name, getattr(self, name)))
        lam = _real("lambda_order", self.lambda_order)
        if not 0.0 < lam < 1.0:
            raise ControllerParameterError("lambda_order", f"must lie in (0, 1), got {lam}")
        set_field("lambda_order", lam)
        memory = self.gl_memory
        if isinstance(memory, float) and memory.is_integer():
            memory = int(memory)
        if isinstance(memory, bool) or not isinstance(memory, (int, np.integer)):
            raise ControllerParameterError("gl_memory", f"must be an integer, got {memory!r}")
        if memory < 1:
            raise ControllerParameterError("gl_memory", f"must be >= 1, got {memory}")
        set_field("gl_memory", int(memory))
        period = _real("sampling_period", self.sampling_period)
        if period <= 0.0:
            raise ControllerParameterError("sampling_period", f"must be > 0, got {period}")
        set_field("sampling_period", period)

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any]) -> ControllerParams:
        """Build from a mapping of ROS parameters; keys that are not fields are ignored
        (they belong to the node: topics, QoS, ``use_sim_time``...)."""
        return cls(**{key: mapping[key] for key in cls.FIELD_NAMES if key in mapping})

    @classmethod
    def from_ros_params_file(
        cls, path: str | os.PathLike[str] | None = None, node_name: str = NODE_NAME
    ) -> ControllerParams:
        """Read the ``ros__parameters`` of ``node_name`` from a ROS 2 params file.

        ``path=None`` reads config/controller.yaml (through ``delta_common.config``);
        fields the file does not set come from that default file.
        """
        file_path = _default_file() if path is None else str(Path(path))
        if node_name == NODE_NAME:
            mapping = _file_parameters(file_path)
        else:
            try:
                mapping = shared_config.load_ros_parameters(file_path, node_name)
            except shared_config.ConfigError as exc:
                raise ControllerParameterError("<file>", str(exc)) from None
        return cls.from_mapping(mapping)

    def replace(self, **changes: Any) -> ControllerParams:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_ros_parameters(self) -> dict[str, Any]:
        """Plain ``{name: value}`` (floats, ints, lists of floats) for ``declare_parameter``."""
        out: dict[str, Any] = {}
        for name in self.FIELD_NAMES:
            value = getattr(self, name)
            out[name] = [float(x) for x in value] if isinstance(value, np.ndarray) else value
        return out

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in self.to_ros_parameters().items())
        return f"ControllerParams({fields})"


class LawDiagnostics(NamedTuple):
    """Copies of one step's diagnostic values, each ``(3,)``."""

    s: NDArray[np.float64]
    n_hat: NDArray[np.float64]
    u: NDArray[np.float64]


def _vector_input(value: Any, name: str) -> NDArray[np.float64]:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ControllerInputError(f"{name} must be {JOINTS} numbers, got {value!r}") from None
    if array.shape != (JOINTS,):
        raise ControllerInputError(f"{name} must have shape ({JOINTS},), got {array.shape}")
    return array


class ControlLaw(ABC):
    """Common state and interface: TDE (eq. 5), torque (eq. 27), diagnostics.

    ``step`` before any ``reset`` resets on its first measurement (robot at rest there).
    After a :class:`ControllerInputError` raised for a non-finite input or torque the law
    re-arms the same way on the next step; a sample out of stamp order or with a bad
    ``tau_applied`` is refused without touching the law's state.
    """

    name: ClassVar[str] = ""

    def __init__(self, params: ControllerParams) -> None:
        if not isinstance(params, ControllerParams):
            raise ControllerParameterError(
                "params", f"must be a ControllerParams, got {type(params).__name__}"
            )
        self.params = params
        self.period = params.sampling_period
        self._diagnostics = np.zeros(3 * JOINTS, dtype=np.float64)
        self._s = self._diagnostics[0:JOINTS]
        self._n_hat = self._diagnostics[JOINTS : 2 * JOINTS]
        self._u = self._diagnostics[2 * JOINTS : 3 * JOINTS]
        self._diagnostics_view = self._diagnostics.view()
        self._diagnostics_view.flags.writeable = False
        self._tde = TimeDelayEstimator(
            params.m_bar, self.period, JOINTS, self._n_hat,
            torque_source=params.tde_torque, torque_limit=params.torque_limit,
            command_timeout=params.command_timeout,
            carry_limit=params.tde_carry * params.torque_limit)
        self._period_ns = max(1, round(self.period * 1e9))
        self._last_stamp_ns: int | None = None
        self._e = np.zeros(JOINTS, dtype=np.float64)
        self._edot = np.zeros(JOINTS, dtype=np.float64)
        self._e_previous = np.zeros(JOINTS, dtype=np.float64)
        self._edot_from_samples = params.edot_source == "sampled_error"
        self._switch = np.zeros(JOINTS, dtype=np.float64)
        self._armed = False
        self._first_sample = True

    def reset(self, q0: ArrayLike) -> None:
        """Start over with the robot at rest at ``q0`` (rad): position history ``q0``,
        zero past torque, error history taken from the first step's error."""
        q = _vector_input(q0, "q0")
        if not np.all(np.isfinite(q)):
            raise ControllerInputError(f"q0 must be finite, got {q}")
        self._tde.reset(q)
        self._last_stamp_ns = None
        self._diagnostics[:] = 0.0
        self._e[:] = 0.0
        self._edot[:] = 0.0
        self._armed = True
        self._first_sample = True
        self._reset_law()

    def _reset_law(self) -> None:  # noqa: B027 - optional hook
        """Law-specific state reset (GL history)."""

    def step(
        self,
        q_meas: NDArray[np.float64],
        q_d: NDArray[np.float64],
        qd_d: NDArray[np.float64],
        qdd_d: NDArray[np.float64],
        tau_applied: NDArray[np.float64] | None = None,
        stamp_ns: int | None = None,
    ) -> NDArray[np.float64]:
        """One sample: measured position and reference in, joint torque (N·m, new array) out.

        ``tau_applied``: the torque applied during the period that ended at this sample, as
        the plant reports it (``/joint_states`` effort), or None (module doc).
        ``stamp_ns``: the sample's stamp; None means one period after the previous sample.
        A stamp more than one period after the previous one is a gap (module doc).

        Raises:
            ControllerInputError: an input is not 3 finite numbers, or the stamp is not
                after the previous sample's.
        """
        return self._sample(q_meas, q_d, qd_d, qdd_d, tau_applied, stamp_ns, True).copy()

    def observe(
        self,
        q_meas: NDArray[np.float64],
        q_d: NDArray[np.float64],
        qd_d: NDArray[np.float64],
        qdd_d: NDArray[np.float64],
        tau_applied: NDArray[np.float64] | None = None,
        stamp_ns: int | None = None,
    ) -> None:
        """Take a sample that no command will answer (a realtime node that wakes to a
        backlog answers only the newest state): the law steps exactly as in :meth:`step`,
        so its memory (the running sum of eq. 27, the error histories) follows every
        sample in stamp order, but the command is not sent (the command the plant holds
        stays the last one sent). Same arguments and errors as :meth:`step`."""
        self._sample(q_meas, q_d, qd_d, qdd_d, tau_applied, stamp_ns, False)

    def _sample(
        self, q_meas: Any, q_d: Any, qd_d: Any, qdd_d: Any, tau_applied: Any,
        stamp_ns: int | None, sent: bool,
    ) -> NDArray[np.float64]:
        q_meas, q_d, qd_d, qdd_d, applied = self._inputs(q_meas, q_d, qd_d, qdd_d, tau_applied)
        periods = self._periods(stamp_ns)
        if not self._armed:
            self.reset(q_meas)
        self._tde.update(q_meas, applied, periods)
        self._track_errors(q_meas, q_d, qd_d, periods)
        self._desired_acceleration(q_meas, q_d, qd_d, qdd_d)
        tau = self._tde.torque(self._u, sent)
        if not math.isfinite(np.dot(self._tde.torque_law, self._tde.torque_law)):
            self._fail(q_meas, q_d, qd_d, qdd_d)
        self._advance_stamp(stamp_ns)
        return tau

    def _inputs(
        self, q_meas: Any, q_d: Any, qd_d: Any, qdd_d: Any, tau_applied: Any
    ) -> tuple[Vector, Vector, Vector, Vector, Vector | None]:
        shape = (JOINTS,)
        if type(q_meas) is not np.ndarray or q_meas.shape != shape:
            q_meas = _vector_input(q_meas, "q_meas")
        if type(q_d) is not np.ndarray or q_d.shape != shape:
            q_d = _vector_input(q_d, "q_d")
        if type(qd_d) is not np.ndarray or qd_d.shape != shape:
            qd_d = _vector_input(qd_d, "qd_d")
        if type(qdd_d) is not np.ndarray or qdd_d.shape != shape:
            qdd_d = _vector_input(qdd_d, "qdd_d")
        if tau_applied is not None:
            if type(tau_applied) is not np.ndarray or tau_applied.shape != shape:
                tau_applied = _vector_input(tau_applied, "tau_applied")
            if not math.isfinite(np.dot(tau_applied, tau_applied)):
                raise ControllerInputError(f"tau_applied must be finite, got {tau_applied}")
        return q_meas, q_d, qd_d, qdd_d, tau_applied

    def _periods(self, stamp_ns: int | None) -> int:
        """Sampling periods from the previous sample to the one stamped ``stamp_ns``."""
        last = self._last_stamp_ns
        if stamp_ns is None or last is None or not self._armed:
            return 1
        periods = (stamp_ns - last + self._period_ns // 2) // self._period_ns
        if periods < 1:
            raise ControllerInputError(
                f"sample stamped {stamp_ns} ns is not after the previous one ({last} ns): "
                "samples must come in stamp order"
            )
        return int(periods)

    def _advance_stamp(self, stamp_ns: int | None) -> None:
        if stamp_ns is not None:
            self._last_stamp_ns = int(stamp_ns)
        elif self._last_stamp_ns is not None:
            self._last_stamp_ns += self._period_ns

    def _track_errors(self, q_meas: Vector, q_d: Vector, qd_d: Vector, periods: int) -> None:
        """Advance the law's error history by one sample (``periods`` after the last):
        ``e`` and ``ė`` (:meth:`_errors`) for TDCIOS and TDC; TDCFOS keeps a GL history."""
        self._errors(q_meas, q_d, qd_d, periods)

    @abstractmethod
    def _desired_acceleration(
        self,
        q_meas: NDArray[np.float64],
        q_d: NDArray[np.float64],
        qd_d: NDArray[np.float64],
        qdd_d: NDArray[np.float64],
    ) -> None:
        """Write ``s`` and ``u`` of this sample (``self._s``, ``self._u``), after
        :meth:`_track_errors` has taken the sample into the error history."""

    def _errors(self, q_meas: Vector, q_d: Vector, qd_d: Vector, periods: int) -> None:
        """``e = q_d - q`` (eq. 6) and ``ė`` (eq. 7) as ``edot_source`` says.

        ``sampled_error``: ``ė_k = (e_k - e_{k-1}) / h`` (GL order 1, eq. 24), with the error
        before the first sample taken equal to the first one (robot at rest, as TDCFOS's
        GL history); after a gap of ``periods`` the difference is over the real interval,
        ``periods · h`` (the missing errors on the straight line). ``reference_velocity``:
        ``ė = q̇_d - q̇`` with the backward-difference ``q̇`` of the TDE
        (:attr:`TimeDelayEstimator.velocity`, over the real interval too).
        """
        e, edot = self._e, self._edot
        np.subtract(q_d, q_meas, out=e)
        if self._edot_from_samples:
            if self._first_sample:
                np.copyto(self._e_previous, e)
                self._first_sample = False
            np.subtract(e, self._e_previous, out=edot)
            np.multiply(edot, 1.0 / self.period if periods == 1 else 1.0 / (periods * self.period),
                        out=edot)
            np.copyto(self._e_previous, e)
        else:
            np.subtract(qd_d, self._tde.velocity, out=edot)

    def _fail(self, *inputs: NDArray[np.float64]) -> None:
        self._armed = False
        for name, value in zip(("q_meas", "q_d", "qd_d", "qdd_d"), inputs, strict=True):
            if not np.all(np.isfinite(value)):
                raise ControllerInputError(f"{name} is not finite: {value}; law re-arms")
        raise ControllerInputError(
            f"{self.name}: non-finite torque (gains or inputs too large); law re-arms"
        )

    @property
    def diagnostics(self) -> NDArray[np.float64]:
        """Read-only ``(9,)`` view ``[s_1..3, n_hat_1..3, u_1..3]`` (:data:`DIAGNOSTIC_NAMES`)
        of the last step, overwritten by the next step (copy it to keep it).

        ``s`` is the sliding surface (eq. 26 / eq. 29); TDC has none and reports ``e``
        there. ``n_hat`` is N̂ of eq. 5 (rad/s²), ``u`` the desired acceleration (rad/s²).
        """
        return self._diagnostics_view

    def diagnostics_named(self) -> LawDiagnostics:
        """Copies of the last step's ``s``, ``n_hat`` and ``u``."""
        return LawDiagnostics(self._s.copy(), self._n_hat.copy(), self._u.copy())


class _SlidingModeLaw(ControlLaw):
    """The sliding-mode form TDCFOS and TDCIOS share, with the sliding gains ``k_d``,
    ``k_p``: ``s = k_d e + a`` and ``u = q̈_d + k_d b + k_p sign(s)``, where TDCFOS takes
    ``a = D^{1-λ} e``, ``b = D^{1+λ} e`` (eqs. 26, 28) and TDCIOS ``a = b = ė`` (eq. 29)."""

    def __init__(self, params: ControllerParams) -> None:
        super().__init__(params)
        self._k_d = np.array(params.k_d)
        self._k_p = np.array(params.k_p)

    @abstractmethod
    def _surface_terms(self) -> tuple[Vector, Vector, Vector]:
        """``(e, a, b)`` of this step (see the class doc)."""

    def _desired_acceleration(
        self, q_meas: Vector, q_d: Vector, qd_d: Vector, qdd_d: Vector
    ) -> None:
        e, surface_term, law_term = self._surface_terms()
        s, u, switch = self._s, self._u, self._switch
        np.multiply(self._k_d, e, out=s)
        np.add(s, surface_term, out=s)  # s (eq. 26 / eq. 29)
        np.sign(s, out=switch)
        np.multiply(switch, self._k_p, out=switch)
        np.multiply(self._k_d, law_term, out=u)
        np.add(u, qdd_d, out=u)
        np.add(u, switch, out=u)  # u (eq. 28 / eq. 29)


class TDCFOSLaw(_SlidingModeLaw):
    """Proposed TDCFOS (eqs. 26-28): fractional surface and fractional derivative term."""

    name = "tdcfos"

    def __init__(self, params: ControllerParams) -> None:
        super().__init__(params)
        lam = params.lambda_order
        self._gl = StreamingGL((1.0 - lam, 1.0 + lam), params.gl_memory, self.period, JOINTS)
        derivatives = self._gl.latest()
        self._d_surface = derivatives[0]  # D^{1-λ} e
        self._d_law = derivatives[1]  # D^{1+λ} e
        self._e_newest = self._e

    def _reset_law(self) -> None:
        self._gl.reset(0.0)

    def _track_errors(self, q_meas: Vector, q_d: Vector, qd_d: Vector, periods: int) -> None:
        if self._first_sample:
            # The robot sat at rest before the start: constant error history.
            np.subtract(q_d, q_meas, out=self._e)
            if not np.all(np.isfinite(self._e)):
                self._fail(q_meas, q_d, qd_d, np.zeros(JOINTS))
            self._gl.reset(self._e)
            self._first_sample = False
        # e = q_d - q (eq. 6), in the history; a gap is filled on the straight line.
        self._e_newest = self._gl.push_difference(q_d, q_meas, missing=periods - 1)

    def _surface_terms(self) -> tuple[Vector, Vector, Vector]:
        # s = k_d e + D^{1-λ} e (eq. 26), u = q̈_d + k_d D^{1+λ} e + k_p sign(s) (eq. 28)
        return self._e_newest, self._d_surface, self._d_law


class TDCIOSLaw(_SlidingModeLaw):
    """Integer-order TDCIOS (eq. 29 corrected): ``u = q̈_d + k_d ė + k_p sign(ė + k_d e)``."""

    name = "tdcios"

    def _surface_terms(self) -> tuple[Vector, Vector, Vector]:
        # s = ė + k_d e, u = q̈_d + k_d ė + k_p sign(s) (eq. 29: k_d ė, not k_d e)
        return self._e, self._edot, self._edot


class TDCLaw(ControlLaw):
    """Conventional TDC (eq. 8 corrected): ``u = q̈_d + k_d ė + k_p e``, own gains.

    No sliding surface: the ``s`` slot of the diagnostics carries ``e``.
    """

    name = "tdc"

    def __init__(self, params: ControllerParams) -> None:
        super().__init__(params)
        self._k_d = np.array(params.tdc_k_d)
        self._k_p = np.array(params.tdc_k_p)

    def _desired_acceleration(
        self, q_meas: Vector, q_d: Vector, qd_d: Vector, qdd_d: Vector
    ) -> None:
        u, term = self._u, self._switch
        np.copyto(self._s, self._e)
        np.multiply(self._k_d, self._edot, out=u)
        np.multiply(self._k_p, self._e, out=term)
        np.add(u, term, out=u)
        np.add(u, qdd_d, out=u)  # eq. 8 with k_p e and q̈_d


_LAWS: dict[str, type[ControlLaw]] = {cls.name: cls for cls in (TDCFOSLaw, TDCIOSLaw, TDCLaw)}
LAW_NAMES: tuple[str, ...] = tuple(_LAWS)
"""Valid law names for :func:`make_law` and the ``law`` parameter."""


def make_law(name: str, params: ControllerParams | None = None) -> ControlLaw:
    """A fresh law by name (``"tdcfos"``, ``"tdcios"``, ``"tdc"``; case-insensitive).

    ``params=None`` uses ``ControllerParams.from_ros_params_file()``.

    Raises:
        ControllerParameterError: unknown name (the message lists the valid ones).
    """
    key = name.strip().lower() if isinstance(name, str) else None
    if key not in _LAWS:
        raise ControllerParameterError(
            "law", f"unknown law {name!r}; valid: {', '.join(LAW_NAMES)}"
        )
    if params is None:
        params = ControllerParams.from_ros_params_file()
    return _LAWS[key](params)
