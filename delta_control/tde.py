"""Time-delay estimation (TDE) of the lumped unknown dynamics (paper eqs. 3-5 and 27).

With ``q̈ = N + M̄⁻¹ τ`` (eq. 3) the unknown term is estimated one delay ``L`` back
(eq. 5): ``N̂_t = q̈_{t-L} - M̄⁻¹ τ_{t-L}``. Here ``L = h`` (one sample) and, because the
controller only measures (quantised) positions, the delayed acceleration is the central
second difference of the last three measured positions (READING-NOTES.md):

    q̈_{t-h} ≈ (q_t - 2 q_{t-h} + q_{t-2h}) / h²

which is exact for a quadratic in time and centred on ``t - h``. The joint velocity at
``t`` is the backward difference ``(q_t - q_{t-h}) / h`` (used for ``ė`` by TDCIOS/TDC).
The TDE torque of eq. 27, ``τ = τ_{t-L} - M̄ q̈_{t-L} + M̄ u``, is algebraically
``M̄ (u - N̂)``, computed that way.

``τ_{t-L}`` (``torque_source``, docs/control.md):

* ``applied`` (default): the torque applied during the period that ended at ``t``, as well
  as the controller can know it, plus a bounded carry of what it did not deliver:

  - the applied torque is what the plant reports it delivered when the caller passes it
    (the drive torque of ``/joint_states`` effort, 0x6077 on a real drive); otherwise
    the last command sent, or zero for a period in which the plant's command watchdog
    (``command_timeout``) had expired;
  - the carry is the part of the law's last torque ``M̄ (u - N̂)`` that was not applied
    (clipped by the law or the drive, zeroed by the watchdog), clipped to
    ``± carry_limit``. The running sum of eq. 27 is the law's memory of the error built
    up since the start (it is an incremental controller, docs/control.md); with the
    applied torque alone (``carry_limit = 0``) an error built while the drive could not
    deliver is forgotten, and only the weak ``k_p sign(s)`` term brings it back
    (seconds). The carry keeps that memory, bounded, so the sum cannot run away;
  - the command sent is ``M̄ (u - N̂)`` clipped to ``± torque_limit`` (the drive's limit):
    nothing beyond what the drive can deliver is asked for.

* ``commanded``: the paper's literal form: the law's own previous torque, no clipping.

Where nothing saturates, no command is late and no sample is missed, both give the same
``τ_{t-L}`` and commands bit for bit (the plant reports the command itself, the carry is
``+0.0``, nothing is clipped), so the law is unchanged.

Gaps: :meth:`TimeDelayEstimator.update` takes the number of sampling periods since the
previous sample. Missing samples are filled on the straight line between the samples
around the gap, so every fixed-``h`` stencil stays on its grid and the backward-difference
velocity is the slope over the real interval. A second difference whose stencil holds a
filled sample would be wrong (zero, or a multiple of the true acceleration), so for the
two samples after a gap ``N̂`` is held at its last value from real samples (the TDE's own
premise: ``N`` changes little over a few periods).

The position history is a double-length ring of three samples (oldest first slice), so
velocity and delayed acceleration are one ``(2 x 3) @ (3 x joints)`` product per sample.
No rclpy import here.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from delta_control.fractional import SampleWindow

__all__ = ["TORQUE_SOURCES", "TimeDelayEstimator"]

TORQUE_SOURCES: tuple[str, ...] = ("applied", "commanded")
"""Valid values of ``tde_torque``: what eq. 5 takes as ``τ_{t-L}`` (module doc)."""


class TimeDelayEstimator:
    """Eq. 5 at ``L = h`` from measured positions and the torque of the last period.

    Call order per sample: :meth:`update` with the measured position (and, if known, the
    torque applied during the period that ended now), which computes :attr:`velocity`,
    :attr:`acceleration_delayed` and :attr:`n_hat`; then :meth:`torque` with the desired
    acceleration ``u`` (eq. 27), which also keeps the command (``sent=False`` for a sample
    that is only observed: its command is not sent). All attributes are preallocated
    arrays that are overwritten each sample.
    """

    _HISTORY = 3  # q_{t-2h}, q_{t-h}, q_t
    #: Samples after a gap whose second-difference stencil holds a filled sample.
    _HOLD_AFTER_GAP = _HISTORY - 1

    def __init__(
        self,
        m_bar: ArrayLike,
        period: float,
        channels: int = 3,
        n_hat_buffer: NDArray[np.float64] | None = None,
        *,
        torque_source: str = "applied",
        torque_limit: ArrayLike | None = None,
        command_timeout: float = math.inf,
        carry_limit: ArrayLike | None = None,
    ) -> None:
        """``m_bar``: the diagonal of M̄ (shape ``(channels,)``, > 0); ``period``: h in s.

        ``n_hat_buffer`` (optional, float64, shape ``(channels,)``) is where ``N̂`` is
        written, e.g. a slice of a law's diagnostics array. ``torque_source``,
        ``torque_limit`` (N·m per channel, None = no clipping), ``command_timeout`` (s) and
        ``carry_limit`` (N·m per channel, None = unbounded) choose ``τ_{t-L}`` and the
        command (module doc). Validation is done by ``ControllerParams``; this class
        trusts its caller.
        """
        self.channels = channels
        self.period = float(period)
        self.m_bar = np.array(m_bar, dtype=np.float64).reshape(channels)
        self._inverse_m_bar = 1.0 / self.m_bar
        self.torque_source = torque_source
        self._literal = torque_source == "commanded"
        limit = np.full(channels, np.inf) if torque_limit is None else torque_limit
        self._upper = np.array(limit, dtype=np.float64).reshape(channels)
        self._lower = -self._upper
        carry = np.full(channels, np.inf) if carry_limit is None else carry_limit
        self._carry_upper = np.array(carry, dtype=np.float64).reshape(channels)
        self._carry_lower = -self._carry_upper
        self._carry = np.zeros(channels, dtype=np.float64)
        # The plant applies a command while (sample time - its stamp) <= timeout, so the
        # period that ends ``age`` periods after the command used it if age - 1 <= this.
        self._timeout_periods = (
            math.inf if math.isinf(command_timeout)
            else math.floor(command_timeout / self.period + 1e-9)
        )
        h = self.period
        # Rows: backward-difference velocity at t, central second difference at t - h;
        # columns: q_{t-2h}, q_{t-h}, q_t (oldest first).
        self._stencil = np.array([[0.0, -1.0, 1.0], [1.0, -2.0, 1.0]]) / np.array([[h], [h * h]])
        self._positions = SampleWindow(self._HISTORY, channels)
        self._derivatives = np.zeros((2, channels), dtype=np.float64)
        self.velocity: NDArray[np.float64] = self._derivatives[0]
        """Backward-difference joint velocity at t, rad/s."""
        self.acceleration_delayed: NDArray[np.float64] = self._derivatives[1]
        """Central-difference joint acceleration at t - h, rad/s²."""
        self.n_hat = np.zeros(channels) if n_hat_buffer is None else n_hat_buffer
        """TDE estimate N̂_t (eq. 5), rad/s²."""
        self.torque_delayed = np.zeros(channels, dtype=np.float64)
        """τ_{t-L} used by the last :meth:`update`, N·m."""
        self.torque_law = np.zeros(channels, dtype=np.float64)
        """``M̄ (u - N̂)`` of the last :meth:`torque` (eq. 27), before the clip, N·m."""
        self.command = np.zeros(channels, dtype=np.float64)
        """The last command of :meth:`torque` (clipped in ``applied``), N·m."""
        self.sent = np.zeros(channels, dtype=np.float64)
        """The last command that was sent to the plant (:meth:`torque` with ``sent``)."""
        self._command_age = 0  # periods from the last command's sample to the newest sample
        self._hold = 0  # samples for which N̂ is held (second difference spans a gap)

    def reset(self, q0: ArrayLike) -> None:
        """Robot at rest at ``q0`` before the start: position history ``q0``, zero torque."""
        self._positions.reset(np.asarray(q0, dtype=np.float64).reshape(self.channels))
        self._derivatives[:] = 0.0
        self.n_hat[:] = 0.0
        self.torque_delayed[:] = 0.0
        self.torque_law[:] = 0.0
        self.command[:] = 0.0
        self.sent[:] = 0.0
        self._command_age = 0
        self._hold = 0


    def _delayed_torque(self, periods: int, applied: NDArray[np.float64] | None) -> None:
        """``τ_{t-L}``: the torque of the period that ended at this sample, plus the
        bounded carry of what was not delivered (module doc)."""
        self._command_age += periods
        delayed = self.torque_delayed
        if self._literal:
            np.copyto(delayed, self.torque_law)
            return
        if applied is not None:
            np.copyto(delayed, applied)
        elif self._command_age - 1 <= self._timeout_periods:
            np.copyto(delayed, self.sent)
        else:  # the plant's watchdog applied zero in that period
            delayed[:] = 0.0
        carry = self._carry
        np.subtract(self.torque_law, delayed, out=carry)
        # Clipped with maximum/minimum: np.clip costs ~4x more on 3-vectors (1 kHz).
        np.maximum(carry, self._carry_lower, out=carry)
        np.minimum(carry, self._carry_upper, out=carry)
        np.add(delayed, carry, out=delayed)

    def update(
        self,
        q_measured: NDArray[np.float64],
        applied: NDArray[np.float64] | None = None,
        periods: int = 1,
    ) -> NDArray[np.float64]:
        """Take the position measured at ``t``; return ``N̂_t`` (eq. 5, a view).

        ``applied``: the torque applied during the period that ended at ``t`` (N·m), as
        the plant reports it, or None (then the clipped last command, or zero past the
        command timeout; ignored with ``torque_source="commanded"``). ``periods``: sampling
        periods since the previous sample (``> 1`` after missed samples; module doc).
        """
        self._delayed_torque(periods, applied)
        if periods > 1:
            # The last min(missing, 2) samples of the gap on the line to q_measured.
            self._positions.fill_line(q_measured, periods - 1, self._HOLD_AFTER_GAP)
            self._hold = self._HOLD_AFTER_GAP
        np.dot(self._stencil, self._positions.push(q_measured), out=self._derivatives)
        if self._hold:
            self._hold -= 1  # N̂ keeps its value from real samples
            return self.n_hat
        np.multiply(self.torque_delayed, self._inverse_m_bar, out=self.n_hat)
        np.subtract(self.acceleration_delayed, self.n_hat, out=self.n_hat)
        return self.n_hat

    def torque(self, u: NDArray[np.float64], sent: bool = True) -> NDArray[np.float64]:
        """Eq. 27: ``τ = τ_{t-L} - M̄ q̈_{t-L} + M̄ u = M̄ (u - N̂)``; the command is that,
        clipped to ``± torque_limit`` with ``torque_source="applied"``.

        ``sent=False``: the command answers a sample that is only observed (it is not sent
        to the plant; the law's memory still advances). Returns the internal array of the
        command (a caller that hands it on must copy it).
        """
        law = self.torque_law
        np.subtract(u, self.n_hat, out=law)
        np.multiply(law, self.m_bar, out=law)
        if self._literal:
            np.copyto(self.command, law)
        else:
            np.maximum(law, self._lower, out=self.command)
            np.minimum(self.command, self._upper, out=self.command)
        if sent:
            np.copyto(self.sent, self.command)
            self._command_age = 0
        return self.command
