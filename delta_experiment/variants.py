"""The laws the experiment compares, by label: a law plus the parameters that set it apart.

The fair comparison (docs/control.md, "One discretisation for every law") needs TDCIOS in
two forms that differ only in how ``ė`` of eq. 7 is formed (``edot_source``):

* ``tdcios``: ``ė`` = backward difference of the sampled ``e`` (GL order 1), the
  ``λ → 0`` limit of TDCFOS: TDCFOS against it isolates the fractional order;
* ``tdcios_rv``: ``ė = q̇_d - q̇`` (analytic reference velocity, backward-difference
  ``q̇``), eq. 7 read literally, the first wave's baseline: against ``tdcios`` it isolates
  the ė estimator.

A label is what the runner, the bags (recorder ``law`` parameter), the tables and the
statistics call a run. No ROS import here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from delta_control.laws import ControllerParams

__all__ = [
    "DEFAULT_LABELS",
    "VARIANTS",
    "LawVariant",
    "UnknownVariantError",
    "variant",
]


class UnknownVariantError(ValueError):
    """A law label that is not in :data:`VARIANTS`."""


@dataclass(frozen=True)
class LawVariant:
    """One column of the tables: ``law`` with ``overrides`` of config/controller.yaml."""

    label: str
    law: str
    title: str
    overrides: dict[str, Any] = field(default_factory=dict)
    description: str = ""

    def params(self, base: ControllerParams | None = None, **changes: Any) -> ControllerParams:
        """The controller parameters of this variant (``base`` or the file's, then the
        variant's overrides, then ``changes``)."""
        base = base if base is not None else ControllerParams()
        return base.replace(law=self.law, **self.overrides, **changes)

    def ros_parameters(self) -> list[str]:
        """``name:=value`` overrides for the controller node's command line."""
        return [f"law:={self.law}", *(f"{k}:={v}" for k, v in self.overrides.items())]

    def switch_parameters(self, base: ControllerParams | None = None) -> dict[str, Any]:
        """Every controller parameter of this variant that a running controller takes (a
        parameter set switches a running graph to it): ``ControllerParams.RUN_TIME_FIELDS``,
        all but the plant's sampling period, torque limit and command watchdog."""
        values = self.params(base).to_ros_parameters()
        return {k: values[k] for k in ControllerParams.RUN_TIME_FIELDS}


VARIANTS: dict[str, LawVariant] = {
    v.label: v
    for v in (
        LawVariant("tdcfos", "tdcfos", "TDCFOS", {},
                   "eqs. 26-28, Table 2 gains, λ = 0.1"),
        LawVariant("tdcios", "tdcios", "TDCIOS", {"edot_source": "sampled_error"},
                   "eq. 29 corrected, ė = backward difference of the sampled e "
                   "(the λ → 0 limit of TDCFOS)"),
        LawVariant("tdcios_rv", "tdcios", "TDCIOS (q̇_d−q̇)",
                   {"edot_source": "reference_velocity"},
                   "eq. 29 corrected, ė = q̇_d − backward-difference q̇ (eq. 7 literally, "
                   "the first wave's baseline)"),
        LawVariant("tdc", "tdc", "TDC", {"edot_source": "sampled_error"},
                   "eq. 8 corrected, own gains, ė sampled"),
        LawVariant("tdc_rv", "tdc", "TDC (q̇_d−q̇)", {"edot_source": "reference_velocity"},
                   "eq. 8 corrected, own gains, ė = q̇_d − q̇"),
    )
}
"""Every label the experiment accepts."""

#: What the main job compares: TDCFOS and both TDCIOS forms.
DEFAULT_LABELS: tuple[str, ...] = ("tdcfos", "tdcios", "tdcios_rv")


def variant(label: str) -> LawVariant:
    """The variant of ``label``.

    Raises:
        UnknownVariantError: naming the valid labels.
    """
    try:
        return VARIANTS[label]
    except KeyError:
        raise UnknownVariantError(
            f"unknown law {label!r}; valid: {', '.join(VARIANTS)}") from None
