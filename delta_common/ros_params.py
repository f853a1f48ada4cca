"""ROS 2 parameters from one declarative table per node, validated at start-up. Uses rclpy.

A node lists its parameters once, as :class:`ParamSpec` rows (name, default, description,
range or choices, array length, read-only), and calls :func:`declare_parameters`. Each row
becomes a parameter declared with a full ``rcl_interfaces/ParameterDescriptor`` (type,
description, ``FloatingPointRange``/``IntegerRange``, ``additional_constraints`` listing the
allowed strings, ``read_only``), so ``--ros-args -p name:=value`` and
``--params-file config/<file>.yaml`` work as on any ROS 2 node, and ``ros2 param describe``
shows the constraints.

Every value (default, ``-p`` override, params file) is checked before it is accepted: type
(an integer is accepted for a float, ``1`` for ``1.0``), finiteness, range (per element for
arrays), allowed strings, array length, and an optional extra check. A bad value raises
:class:`ParameterValidationError` whose message is ONE line naming the parameter;
:func:`delta_common.node_main.run_node` turns it into that line on stderr and exit code 2.
Overrides that match no declared parameter (a typo such as ``lamda_order``) are an error
too, unless ``allow_unknown=True``. Parameters that are not read-only stay validated when
changed at run time (``ros2 param set``) through an on-set-parameters callback.

Usage (a node's parameter table)::

    CONTROLLER_PARAMS = (
        ParamSpec("law", "tdcfos", "control law", choices=("tdcfos", "tdcios", "tdc")),
        ParamSpec("lambda_order", 0.1, "fractional order λ of eq. (13)", range=(0.0, 1.0)),
        ParamSpec("k_d", [1800.474] * 3, "surface gain K_D per joint", length=3,
                  range=(0.0, 1e6)),
        ParamSpec("gl_memory", 1000, "GL short memory N", range=(1, 100_000), read_only=True),
    )
    values = declare_parameters(node, CONTROLLER_PARAMS)
    values.law, values["k_d"]          # validated Python values (lists for arrays)
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import yaml

ParamValue = bool | int | float | str | list[bool] | list[int] | list[float] | list[str]


class ParameterValidationError(ValueError):
    """A parameter value (or a params file) was rejected; the message is one line."""

    def __init__(self, message: str, parameter: str | None = None) -> None:
        super().__init__(" ".join(str(message).split()))
        self.parameter = parameter


class ParamSpecError(TypeError):
    """A :class:`ParamSpec` itself is inconsistent (a programming error in a node)."""


class ParamKind(Enum):
    """The parameter types a spec can have (a subset of ``rcl_interfaces/ParameterType``)."""

    BOOL = "bool"
    INT = "integer"
    FLOAT = "double"
    STR = "string"
    BOOL_ARRAY = "bool[]"
    INT_ARRAY = "integer[]"
    FLOAT_ARRAY = "double[]"
    STR_ARRAY = "string[]"

    @property
    def is_array(self) -> bool:
        """True for the ``[]`` kinds."""
        return self.value.endswith("[]")

    @property
    def element(self) -> ParamKind:
        """The scalar kind of an array kind (itself for a scalar)."""
        return ParamKind(self.value[:-2]) if self.is_array else self

    def parameter_type(self) -> int:
        """The ``rcl_interfaces.msg.ParameterType`` constant."""
        from rcl_interfaces.msg import ParameterType

        return {
            ParamKind.BOOL: ParameterType.PARAMETER_BOOL,
            ParamKind.INT: ParameterType.PARAMETER_INTEGER,
            ParamKind.FLOAT: ParameterType.PARAMETER_DOUBLE,
            ParamKind.STR: ParameterType.PARAMETER_STRING,
            ParamKind.BOOL_ARRAY: ParameterType.PARAMETER_BOOL_ARRAY,
            ParamKind.INT_ARRAY: ParameterType.PARAMETER_INTEGER_ARRAY,
            ParamKind.FLOAT_ARRAY: ParameterType.PARAMETER_DOUBLE_ARRAY,
            ParamKind.STR_ARRAY: ParameterType.PARAMETER_STRING_ARRAY,
        }[self]


def _scalar_kind(value: Any) -> ParamKind | None:
    if isinstance(value, bool):
        return ParamKind.BOOL
    if isinstance(value, int):
        return ParamKind.INT
    if isinstance(value, float):
        return ParamKind.FLOAT
    if isinstance(value, str):
        return ParamKind.STR
    return None


def infer_kind(value: Any) -> ParamKind | None:
    """The kind of a default value (None if it has none, e.g. an empty list)."""
    scalar = _scalar_kind(value)
    if scalar is not None:
        return scalar
    if isinstance(value, list | tuple) and value:
        kinds = {_scalar_kind(v) for v in value}
        if kinds == {ParamKind.INT, ParamKind.FLOAT}:
            return ParamKind.FLOAT_ARRAY
        if len(kinds) == 1 and None not in kinds:
            (kind,) = kinds
            return ParamKind(kind.value + "[]")
    return None


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


@dataclass(frozen=True)
class ParamSpec:
    """One row of a node's parameter table.

    ``range`` is inclusive and applies to every element of an array; ``choices`` (strings
    only) lists the allowed values; ``length`` fixes an array's length; ``check`` is an extra
    test returning a rejection reason or None. ``kind`` is inferred from ``default`` unless
    given (give it for empty-list defaults, or ``ParamKind.FLOAT`` with an integer default).
    """

    name: str
    default: ParamValue
    description: str
    range: tuple[float, float] | None = None
    choices: tuple[str, ...] | None = None
    length: int | None = None
    read_only: bool = False
    unit: str = ""
    kind: ParamKind | None = None
    allow_nonfinite: bool = False
    check: Callable[[Any], str | None] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        kind = self.kind or infer_kind(self.default)
        if kind is None:
            raise ParamSpecError(
                f"parameter '{self.name}': cannot infer a type from {self.default!r};"
                " give kind="
            )
        object.__setattr__(self, "kind", kind)
        if self.choices is not None:
            if kind.element is not ParamKind.STR:
                raise ParamSpecError(f"parameter '{self.name}': choices need a string type")
            object.__setattr__(self, "choices", tuple(self.choices))
        if self.range is not None:
            if kind.element not in (ParamKind.INT, ParamKind.FLOAT):
                raise ParamSpecError(f"parameter '{self.name}': range needs a numeric type")
            lo, hi = self.range
            if not lo <= hi:
                raise ParamSpecError(f"parameter '{self.name}': empty range {self.range}")
            if kind.element is ParamKind.INT and not (float(lo).is_integer()
                                                      and float(hi).is_integer()):
                raise ParamSpecError(f"parameter '{self.name}': integer range {self.range}")
        if self.length is not None and not kind.is_array:
            raise ParamSpecError(f"parameter '{self.name}': length needs an array type")
        try:
            object.__setattr__(self, "default", self.validate(self.default))
        except ParameterValidationError as exc:
            raise ParamSpecError(f"default rejected: {exc}") from None

    @property
    def param_kind(self) -> ParamKind:
        """The (inferred or given) kind; never None after construction."""
        assert self.kind is not None
        return self.kind

    # -- validation ---------------------------------------------------------------------
    def _fail(self, reason: str) -> ParameterValidationError:
        return ParameterValidationError(f"parameter '{self.name}': {reason}", self.name)

    def _coerce_scalar(self, value: Any, kind: ParamKind, label: str) -> Any:
        if kind is ParamKind.FLOAT:
            if isinstance(value, int | float) and not isinstance(value, bool):
                value = float(value)
                if not self.allow_nonfinite and not math.isfinite(value):
                    raise self._fail(f"{label} {value} is not finite")
                return value
        elif kind is ParamKind.INT:
            if isinstance(value, int) and not isinstance(value, bool):
                return int(value)
        elif kind is ParamKind.BOOL:
            if isinstance(value, bool):
                return value
        elif kind is ParamKind.STR and isinstance(value, str):
            return value
        raise self._fail(
            f"{label} {_show(value)} has type {type(value).__name__}, expected {kind.value}"
        )

    def _check_element(self, value: Any, label: str) -> None:
        if self.range is not None:
            lo, hi = self.range
            if not lo <= value <= hi:
                raise self._fail(f"{label} {value!r} is outside [{lo}, {hi}]{self._unit()}")
        if self.choices is not None and value not in self.choices:
            raise self._fail(f"{label} {value!r} is not one of: {', '.join(self.choices)}")

    def _unit(self) -> str:
        return f" {self.unit}" if self.unit else ""

    def validate(self, value: Any) -> ParamValue:
        """The value, coerced to this spec's type; :class:`ParameterValidationError` if bad."""
        kind = self.param_kind
        if kind.is_array:
            if isinstance(value, str | bytes) or not isinstance(value, Sequence | Iterable):
                raise self._fail(f"value {_show(value)} is not a list ({kind.value})")
            items = list(value)
            if self.length is not None and len(items) != self.length:
                raise self._fail(f"has {len(items)} values, expected {self.length}")
            out = []
            for i, item in enumerate(items):
                element = self._coerce_scalar(item, kind.element, f"element [{i}]")
                self._check_element(element, f"element [{i}]")
                out.append(element)
            result: Any = out
        else:
            result = self._coerce_scalar(value, kind, "value")
            self._check_element(result, "value")
        if self.check is not None:
            reason = self.check(result)
            if reason:
                raise self._fail(reason)
        return result

    # -- ROS descriptor -----------------------------------------------------------------
    def constraints_text(self) -> str:
        """Human-readable constraints (``additional_constraints`` of the descriptor)."""
        parts = []
        if self.choices is not None:
            parts.append("one of: " + ", ".join(self.choices))
        if self.range is not None:
            element = "each element " if self.param_kind.is_array else ""
            parts.append(f"{element}in [{self.range[0]}, {self.range[1]}]{self._unit()}")
        if self.length is not None:
            parts.append(f"exactly {self.length} values")
        if self.param_kind.element is ParamKind.FLOAT and not self.allow_nonfinite:
            parts.append("finite")
        return "; ".join(parts)

    def descriptor(self) -> Any:
        """The ``rcl_interfaces/ParameterDescriptor`` of this row."""
        from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

        desc = ParameterDescriptor()
        desc.name = self.name
        desc.type = self.param_kind.parameter_type()
        desc.description = self.description + (f" [{self.unit}]" if self.unit else "")
        desc.additional_constraints = self.constraints_text()
        desc.read_only = self.read_only
        if self.range is not None and not self.param_kind.is_array:
            lo, hi = self.range
            if self.param_kind is ParamKind.FLOAT:
                desc.floating_point_range = [
                    FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)
                ]
            else:
                desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
        return desc


class ParameterValues(Mapping[str, Any]):
    """The validated values of a node's parameters; also readable as attributes."""

    def __init__(self, values: Mapping[str, Any]) -> None:
        object.__setattr__(self, "_values", dict(values))

    def __getitem__(self, name: str) -> Any:
        return self._values[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __getattr__(self, name: str) -> Any:
        try:
            return self._values[name]
        except KeyError:
            raise AttributeError(f"no parameter '{name}'") from None

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("parameter values are read-only")

    def __repr__(self) -> str:
        return f"ParameterValues({self._values!r})"


def _check_spec_table(specs: Sequence[ParamSpec]) -> dict[str, ParamSpec]:
    table: dict[str, ParamSpec] = {}
    for spec in specs:
        if not isinstance(spec, ParamSpec):
            raise ParamSpecError(f"not a ParamSpec: {spec!r}")
        if spec.name in table:
            raise ParamSpecError(f"parameter '{spec.name}' listed twice")
        table[spec.name] = spec
    return table


def _plain(value: Any) -> Any:
    """rclpy returns array.array for numeric arrays: make them lists."""
    if isinstance(value, str | bytes | bool | int | float) or value is None:
        return value
    return list(value)


#: Parameter names given to every node of a composed process (a bare ``-p name:=value``, a
#: ``/**`` params-file section): a node that has no such parameter ignores them
#: (``delta_compose`` sets this and checks that some node of the process has each).
SHARED_OVERRIDES: set[str] = set()
#: Parameter names declared by the nodes of this process so far.
DECLARED_NAMES: set[str] = set()


def declare_parameters(
    node: Any, specs: Sequence[ParamSpec], *, allow_unknown: bool = False
) -> ParameterValues:
    """Declare every row of ``specs`` on ``node``; validated values, or one-line errors.

    Values come from, in order: ``--params-file``/``-p`` overrides, then the spec default.
    Raises :class:`ParameterValidationError` for the first bad value, and for overrides
    naming no parameter of this node (unless ``allow_unknown``).
    """
    from rclpy.exceptions import (
        InvalidParameterTypeException,
        InvalidParameterValueException,
        ParameterAlreadyDeclaredException,
        ParameterException,
    )
    from rclpy.parameter import Parameter

    table = _check_spec_table(specs)
    # rclpy keeps the command-line / params-file overrides of this node here (rclpy 7.x);
    # read them to validate (and coerce int -> float) before declaring.
    overrides: dict[str, Any] = getattr(node, "_parameter_overrides", {})
    if not allow_unknown:
        unknown = sorted(
            name for name in overrides if name not in table and not node.has_parameter(name)
            and name not in SHARED_OVERRIDES
        )
        if unknown:
            known = ", ".join(sorted(table))
            raise ParameterValidationError(
                f"unknown parameter '{unknown[0]}' for node '{node.get_name()}'"
                f" (declared: {known})",
                unknown[0],
            )
    values: dict[str, Any] = {}
    for name, spec in table.items():
        if name in overrides:
            given = _plain(overrides[name].value)
            value = spec.validate(given)
            overrides[name] = Parameter(name, value=value)  # coerced, e.g. 1 -> 1.0
        else:
            value = spec.default
        try:
            declared = node.declare_parameter(name, spec.default, spec.descriptor())
        except (
            InvalidParameterTypeException,
            InvalidParameterValueException,
            ParameterAlreadyDeclaredException,
            ParameterException,
        ) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ParameterValidationError(f"parameter '{name}': {first}", name) from None
        values[name] = _plain(declared.value)
    _install_runtime_validation(node, table)
    DECLARED_NAMES.update(table)
    return ParameterValues(values)


def _install_runtime_validation(node: Any, table: Mapping[str, ParamSpec]) -> None:
    from rcl_interfaces.msg import SetParametersResult

    def on_set(parameters: list[Any]) -> Any:
        for parameter in parameters:
            spec = table.get(parameter.name)
            if spec is None:
                continue
            try:
                spec.validate(_plain(parameter.value))
            except ParameterValidationError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)


# -- params files and ROS arguments, before rclpy.init ------------------------------------
def params_files_in(args: Sequence[str]) -> list[str]:
    """The ``--params-file`` paths among ``args`` (inside ``--ros-args`` sections)."""
    paths = []
    in_ros = False
    for i, arg in enumerate(args):
        if arg == "--ros-args":
            in_ros = True
        elif arg == "--":
            in_ros = False
        elif in_ros and arg == "--params-file" and i + 1 < len(args):
            paths.append(args[i + 1])
    return paths


def check_params_files(args: Sequence[str]) -> None:
    """One-line :class:`ParameterValidationError` for a missing or malformed params file.

    rclpy would raise a long ``RCLError`` from ``rclpy.init``; this gives the reason first.
    """
    for path in params_files_in(args):
        if not os.path.isfile(path):
            raise ParameterValidationError(f"params file not found: {path}")
        try:
            with open(path, encoding="utf-8") as stream:
                data = yaml.safe_load(stream)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}" if mark is not None else ""
            problem = getattr(exc, "problem", None) or type(exc).__name__
            raise ParameterValidationError(
                f"params file {path}: malformed YAML{where}: {problem}"
            ) from None
        except OSError as exc:
            raise ParameterValidationError(f"params file {path}: {exc.strerror}") from None
        if not isinstance(data, dict) or not all(
            isinstance(section, dict) and isinstance(section.get("ros__parameters"), dict)
            for section in data.values()
        ):
            raise ParameterValidationError(
                f"params file {path}: expected '<node name>: ros__parameters: {{...}}' sections"
            )


def parameter_table(specs: Sequence[ParamSpec]) -> str:
    """A Markdown table of ``specs`` (for READMEs and ``--help`` texts)."""
    rows = ["| parameter | type | default | constraints | description |", "|---|---|---|---|---|"]
    for spec in specs:
        ro = " (read-only)" if spec.read_only else ""
        desc = spec.description + (f" [{spec.unit}]" if spec.unit else "")
        rows.append(
            f"| `{spec.name}` | {spec.param_kind.value} | `{spec.default!r}` |"
            f" {spec.constraints_text()}{ro} | {desc} |"
        )
    return "\n".join(rows)


def load_config(loader: Callable[[str | None], Any], name: str, path: str) -> Any:
    """``loader(path)`` for the file a parameter ``name`` names (empty: the shipped one); a
    missing or malformed file is a bad parameter (one line)."""
    from delta_common.config import ConfigError

    try:
        return loader(path or None)
    except ConfigError as exc:
        raise ParameterValidationError(f"parameter '{name}': {exc}", name) from None
