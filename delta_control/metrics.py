"""Tracking and chattering metrics as the paper reports them (Tables 3-4, abstract).

* per joint: RMSE and MAE, where MAE is the paper's *maximum* absolute error;
* aggregates (READING-NOTES.md): the Euclidean norm of the joint RMSEs (the abstract's
  "RMS error of 0.024" = ‖(0.0143, 0.0158, 0.01)‖ = 0.0235) and the largest joint MAE
  (0.097);
* reductions in percent, ``(1 - candidate / baseline) * 100`` (49.6 % and 38.6 %);
* chattering (the paper's stated limitation, no figure given there): total variation of
  the torque per second, per joint, ``Σ_k |τ_{k+1} - τ_k| / ((n - 1) h)`` in N·m/s.

No rclpy import here.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "MetricsError",
    "TrackingMetrics",
    "chattering_total_variation",
    "reduction_percent",
    "tracking_metrics",
]


class MetricsError(ValueError):
    """Metrics were asked of badly shaped, empty or non-finite data."""


def _joint_series(name: str, value: ArrayLike) -> NDArray[np.float64]:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise MetricsError(f"{name} must be numbers, got {type(value).__name__}") from None
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2 or array.shape[0] < 1 or array.shape[1] < 1:
        raise MetricsError(f"{name} must have shape (n, joints) with n >= 1, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise MetricsError(f"{name} holds NaN or infinite values")
    return array


@dataclasses.dataclass(frozen=True, eq=False)
class TrackingMetrics:
    """Per-joint errors and the paper's two aggregates (units of the inputs, rad assumed).

    Attributes:
        rmse: root-mean-square error per joint, shape ``(joints,)``.
        mae: maximum absolute error per joint (the paper's "MAE"), shape ``(joints,)``.
        rmse_norm: Euclidean norm of ``rmse`` (the abstract's RMS figure).
        mae_max: largest entry of ``mae`` (the abstract's MAE figure).
    """

    rmse: NDArray[np.float64]
    mae: NDArray[np.float64]
    rmse_norm: float
    mae_max: float

    @classmethod
    def from_joint_values(cls, rmse: ArrayLike, mae: ArrayLike) -> TrackingMetrics:
        """Aggregate given per-joint RMSE and MAE values (e.g. the paper's Table 3)."""
        rmse_array = _joint_series("rmse", rmse).ravel()
        mae_array = _joint_series("mae", mae).ravel()
        if rmse_array.shape != mae_array.shape:
            raise MetricsError(
                f"rmse and mae must have the same length, got {rmse_array.size} and "
                f"{mae_array.size}"
            )
        if np.any(rmse_array < 0.0) or np.any(mae_array < 0.0):
            raise MetricsError("rmse and mae must be >= 0")
        rmse_array.flags.writeable = False
        mae_array.flags.writeable = False
        return cls(
            rmse=rmse_array,
            mae=mae_array,
            rmse_norm=float(np.linalg.norm(rmse_array)),
            mae_max=float(np.max(mae_array)),
        )

    def as_dict(self) -> dict[str, float | list[float]]:
        """Plain values (lists and floats) for tables, JSON or YAML."""
        return {
            "rmse": [float(x) for x in self.rmse],
            "mae": [float(x) for x in self.mae],
            "rmse_norm": self.rmse_norm,
            "mae_max": self.mae_max,
        }


def tracking_metrics(q_d: ArrayLike, q: ArrayLike) -> TrackingMetrics:
    """RMSE and MAE (maximum absolute error) per joint of ``e = q_d - q``, and aggregates.

    Args:
        q_d: desired joint positions, shape ``(n, joints)`` (or ``(n,)`` for one joint).
        q: actual joint positions, same shape.

    Raises:
        MetricsError: shapes differ, no samples, or NaN/inf values.
    """
    desired = _joint_series("q_d", q_d)
    actual = _joint_series("q", q)
    if desired.shape != actual.shape:
        raise MetricsError(f"q_d and q differ in shape: {desired.shape} vs {actual.shape}")
    error = desired - actual
    rmse = np.sqrt(np.mean(error * error, axis=0))
    mae = np.max(np.abs(error), axis=0)
    return TrackingMetrics.from_joint_values(rmse, mae)


def reduction_percent(
    baseline: float | ArrayLike, candidate: float | ArrayLike
) -> float | NDArray[np.float64]:
    """``(1 - candidate / baseline) * 100``: how much smaller ``candidate`` is, in percent.

    Works element-wise on arrays (per-joint reductions); a float for scalar inputs.

    Raises:
        MetricsError: a baseline of zero, or non-finite values.
    """
    base = np.asarray(baseline, dtype=np.float64)
    cand = np.asarray(candidate, dtype=np.float64)
    if not (np.all(np.isfinite(base)) and np.all(np.isfinite(cand))):
        raise MetricsError("baseline and candidate must be finite")
    if np.any(base == 0.0):
        raise MetricsError("baseline must be non-zero")
    try:
        result = (1.0 - cand / base) * 100.0
    except ValueError as exc:
        raise MetricsError(f"baseline and candidate do not broadcast: {exc}") from None
    return float(result) if result.ndim == 0 else result


def chattering_total_variation(tau: ArrayLike, period: float) -> NDArray[np.float64]:
    """Total variation of the torque per second, per joint: ``Σ|Δτ| / ((n-1) h)`` (N·m/s).

    A chattering measure (the paper names chattering of ``sign(s)`` as its limitation but
    gives no figure): a smooth torque scores close to its mean slope, a switching torque
    scores ``2 × amplitude × switching frequency``.

    Args:
        tau: applied or commanded torques, shape ``(n, joints)``, ``n >= 2``.
        period: sampling period ``h`` in seconds.
    """
    torques = _joint_series("tau", tau)
    if torques.shape[0] < 2:
        raise MetricsError("tau needs at least 2 samples")
    h = float(period)
    if not (math.isfinite(h) and h > 0.0):
        raise MetricsError(f"period must be finite and > 0, got {period!r}")
    variation = np.sum(np.abs(np.diff(torques, axis=0)), axis=0)
    return variation / ((torques.shape[0] - 1) * h)
