"""Time-delay estimation (TDE) of the lumped unknown dynamics (paper eqs. 3-5 and 27).

With ``q̈ = N + M̄⁻¹ τ`` (eq. 3) the unknown term is estimated one delay ``L`` back
(eq. 5): ``N̂_t = q̈_{t-L} - M̄⁻¹ τ_{t-L}``. Here ``L = h`` (one sample) and, because the
controller only measures (quantised) positions, the delayed acceleration is the central
second difference of the last three measured positions (READING-NOTES.md):

    q̈_{t-h} ≈ (q_t - 2 q_{t-h} + q_{t-2h}) / h²

which is exact for a quadratic in time and centred on ``t - h``. The joint velocity at
``t`` is the backward difference ``(q_t - q_{t-h}) / h`` (used for ``ė`` by TDCIOS/TDC).
``τ_{t-L}`` is the controller's own previous command. The TDE torque of eq. 27,
``τ = τ_{t-L} - M̄ q̈_{t-L} + M̄ u``, is algebraically ``M̄ (u - N̂)``, computed that way.

The position history is a double-length ring of three samples (oldest first slice), so
velocity and delayed acceleration are one ``(2 x 3) @ (3 x joints)`` product per sample.
No rclpy import here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["TimeDelayEstimator"]


class TimeDelayEstimator:
    """Eq. 5 at ``L = h`` from measured positions and the controller's past torques.

    Call order per sample: :meth:`update` with the measured position (computes
    :attr:`velocity`, :attr:`acceleration_delayed`, :attr:`n_hat`), then
    :meth:`torque` with the desired acceleration ``u`` (eq. 27), which also stores the
    command as ``τ_{t-L}`` for the next sample. All attributes are preallocated arrays
    that are overwritten each sample.
    """

    _HISTORY = 3  # q_{t-2h}, q_{t-h}, q_t

    def __init__(
        self,
        m_bar: ArrayLike,
        period: float,
        channels: int = 3,
        n_hat_buffer: NDArray[np.float64] | None = None,
    ) -> None:
        """``m_bar``: the diagonal of M̄ (shape ``(channels,)``, > 0); ``period``: h in s.

        ``n_hat_buffer`` (optional, float64, shape ``(channels,)``) is where ``N̂`` is
        written, e.g. a slice of a law's diagnostics array. Validation of ``m_bar`` and
        ``period`` is done by ``ControllerParams``; this class trusts its caller.
        """
        self.channels = channels
        self.period = float(period)
        self.m_bar = np.array(m_bar, dtype=np.float64).reshape(channels)
        self._inverse_m_bar = 1.0 / self.m_bar
        h = self.period
        # Rows: backward-difference velocity at t, central second difference at t - h;
        # columns: q_{t-2h}, q_{t-h}, q_t (oldest first).
        self._stencil = np.array([[0.0, -1.0, 1.0], [1.0, -2.0, 1.0]]) / np.array([[h], [h * h]])
        window = self._HISTORY
        self._history = np.zeros((2 * window, channels), dtype=np.float64)
        self._rows_low = [self._history[i] for i in range(window)]
        self._rows_high = [self._history[i + window] for i in range(window)]
        self._windows = [self._history[i + 1 : i + 1 + window] for i in range(window)]
        self._position = window - 1
        self._derivatives = np.zeros((2, channels), dtype=np.float64)
        self.velocity: NDArray[np.float64] = self._derivatives[0]
        """Backward-difference joint velocity at t, rad/s."""
        self.acceleration_delayed: NDArray[np.float64] = self._derivatives[1]
        """Central-difference joint acceleration at t - h, rad/s²."""
        self.n_hat = np.zeros(channels) if n_hat_buffer is None else n_hat_buffer
        """TDE estimate N̂_t (eq. 5), rad/s²."""
        self.torque_delayed = np.zeros(channels, dtype=np.float64)
        """τ_{t-L}: the previous command, N·m."""

    def reset(self, q0: ArrayLike) -> None:
        """Robot at rest at ``q0`` before the start: position history ``q0``, zero torque."""
        self._history[:] = np.asarray(q0, dtype=np.float64).reshape(self.channels)
        self._position = self._HISTORY - 1
        self._derivatives[:] = 0.0
        self.n_hat[:] = 0.0
        self.torque_delayed[:] = 0.0

    def update(self, q_measured: NDArray[np.float64]) -> NDArray[np.float64]:
        """Take the position measured at ``t``; return ``N̂_t`` (eq. 5, a view)."""
        position = self._position + 1
        if position == self._HISTORY:
            position = 0
        self._position = position
        np.copyto(self._rows_low[position], q_measured)
        np.copyto(self._rows_high[position], q_measured)
        np.dot(self._stencil, self._windows[position], out=self._derivatives)
        np.multiply(self.torque_delayed, self._inverse_m_bar, out=self.n_hat)
        np.subtract(self.acceleration_delayed, self.n_hat, out=self.n_hat)
        return self.n_hat

    def torque(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Eq. 27: ``τ = τ_{t-L} - M̄ q̈_{t-L} + M̄ u = M̄ (u - N̂)``.

        Returns the internal array that is kept as ``τ_{t-L}`` for the next sample (a
        caller that hands it on must copy it).
        """
        np.subtract(u, self.n_hat, out=self.torque_delayed)
        np.multiply(self.torque_delayed, self.m_bar, out=self.torque_delayed)
        return self.torque_delayed
