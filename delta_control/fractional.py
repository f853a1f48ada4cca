"""Grünwald-Letnikov (GL) fractional operators of any real order (paper eqs. 23-25).

``D^a f(t_k) ≈ h^-a Σ_{j=0..N} c_j^a f(t_{k-j})`` (eq. 24, short-memory form) with the
binomial weights ``c_0 = 1``, ``c_j = (1 - (1+a)/j) c_{j-1}`` (eq. 25). A negative order is a
fractional integral, order 0 the identity, order 1 the backward difference, order 2 the
second backward difference; orders above 1 (the ``1+λ`` of eq. 28) use the same recursion.

The memory ``N`` (short-memory principle) is not given in the paper; here it is the number
of *past* samples that enter the sum, so a window holds ``N + 1`` samples and memory 1 is
the shortest that still makes order 1 a backward difference.

Two implementations that are tested against each other:

* :func:`gl_batch` — the batch formula over a whole recorded signal (a convolution), with
  the lower terminal at the first sample (samples before it count as zero, as in eq. 24
  whose sum stops at ``j = k``);
* :class:`StreamingGL` — one sample (a vector, e.g. three joints) at a time, O(N) per
  sample, several orders sharing one history buffer (one ``(orders x N+1) @ (N+1 x
  channels)`` product). The history is a double-length ring buffer: every sample is
  written at ``i`` and ``i + N + 1`` so that the last ``N + 1`` samples are always one
  contiguous, oldest-first slice and no ``np.roll`` (no copy) is needed.

No rclpy import here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "FractionalOperatorError",
    "SampleWindow",
    "StreamingGL",
    "gl_batch",
    "gl_coefficients",
]


class FractionalOperatorError(ValueError):
    """A GL operator was given a bad order, memory, period or sample."""


def _check_order(order: float) -> float:
    try:
        value = float(order)
    except (TypeError, ValueError):
        raise FractionalOperatorError(f"order must be a real number, got {order!r}") from None
    if not math.isfinite(value):
        raise FractionalOperatorError(f"order must be finite, got {value}")
    return value


def _check_count(value: int, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise FractionalOperatorError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise FractionalOperatorError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _check_period(period: float) -> float:
    try:
        value = float(period)
    except (TypeError, ValueError):
        raise FractionalOperatorError(f"period must be a number, got {period!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise FractionalOperatorError(f"period must be finite and > 0, got {value}")
    return value


def gl_coefficients(order: float, n: int) -> NDArray[np.float64]:
    """The first ``n`` GL weights ``c_0 .. c_{n-1}`` of ``order`` (eq. 25).

    ``c_0 = 1`` and ``c_j = (1 - (1 + order)/j) c_{j-1}``, which equals
    ``(-1)^j binom(order, j)`` (eq. 24). A window of memory ``N`` needs ``n = N + 1``.

    Raises:
        FractionalOperatorError: ``order`` not a finite real, or ``n`` not an integer >= 1.
    """
    a = _check_order(order)
    count = _check_count(n, "n", 1)
    coefficients = np.empty(count, dtype=np.float64)
    coefficients[0] = 1.0
    if count > 1:
        j = np.arange(1, count, dtype=np.float64)
        np.cumprod(1.0 - (1.0 + a) / j, out=coefficients[1:])
    return coefficients


def gl_batch(
    signal: ArrayLike, order: float, period: float, memory: int | None = None
) -> NDArray[np.float64]:
    """Batch GL formula (eq. 24) over a whole signal, sample by sample.

    ``out[k] = h^-order Σ_{j=0..min(k, N)} c_j f[k-j]``: the lower terminal is the first
    sample; ``memory=None`` keeps the full memory (``N = k``, the paper's eq. 24).

    Args:
        signal: shape ``(n,)`` or ``(n, channels)``, samples at period ``h``.
        order: real order ``a`` (negative = fractional integral).
        period: sampling period ``h`` in seconds.
        memory: short memory ``N >= 1`` (past samples in the sum) or None for full memory.

    Returns:
        Array of the signal's shape.
    """
    a = _check_order(order)
    h = _check_period(period)
    data = np.asarray(signal, dtype=np.float64)
    if data.ndim not in (1, 2) or data.shape[0] < 1:
        raise FractionalOperatorError(
            f"signal must have shape (n,) or (n, channels) with n >= 1, got {data.shape}"
        )
    if not np.all(np.isfinite(data)):
        raise FractionalOperatorError("signal holds NaN or infinite values")
    length = data.shape[0]
    window = length if memory is None else min(_check_count(memory, "memory", 1) + 1, length)
    weights = gl_coefficients(a, window) * h**-a
    columns = data.reshape(length, -1)
    result = np.empty_like(columns)
    for channel in range(columns.shape[1]):
        result[:, channel] = np.convolve(columns[:, channel], weights)[:length]
    return result.reshape(data.shape)


class SampleWindow:
    """The newest ``size`` samples of ``channels`` values as one contiguous
    ``(size, channels)`` array, oldest first, with no copy per sample.

    Each sample is written at rows ``p`` and ``p + size`` of a ``2 size``-row buffer, so
    rows ``p + 1 .. p + size`` are the window that ends with it (the views are made once:
    no slicing cost per sample). The GL sums (eq. 24, :class:`StreamingGL`) and the TDE's
    difference stencils (eq. 5, :class:`~delta_control.tde.TimeDelayEstimator`) take their
    dot products on :attr:`window`.
    """

    def __init__(self, size: int, channels: int) -> None:
        self.size = size
        self._buffer = np.zeros((2 * size, channels), dtype=np.float64)
        self._low = [self._buffer[i] for i in range(size)]
        self._high = [self._buffer[i + size] for i in range(size)]
        self._windows = [self._buffer[i + 1 : i + 1 + size] for i in range(size)]
        self._position = size - 1

    def reset(self, fill: float | NDArray[np.float64]) -> None:
        """Every sample becomes ``fill`` (a scalar or one ``(channels,)`` row)."""
        self._buffer[:] = fill
        self._position = self.size - 1

    @property
    def newest(self) -> NDArray[np.float64]:
        """The newest sample (a view of its row)."""
        return self._low[self._position]

    @property
    def window(self) -> NDArray[np.float64]:
        """The ``(size, channels)`` window ending with the newest sample (a view)."""
        return self._windows[self._position]

    def _advance(self) -> int:
        position = self._position + 1
        if position == self.size:
            position = 0
        self._position = position
        return position

    def push(self, sample: NDArray[np.float64]) -> NDArray[np.float64]:
        """Append ``sample``; the window that ends with it (a view)."""
        position = self._advance()
        np.copyto(self._low[position], sample)
        np.copyto(self._high[position], sample)
        return self._windows[position]

    def push_difference(self, minuend: NDArray[np.float64],
                        subtrahend: NDArray[np.float64]) -> NDArray[np.float64]:
        """Append ``minuend - subtrahend``, computed in place in its row; that row."""
        position = self._advance()
        newest = self._low[position]
        np.subtract(minuend, subtrahend, out=newest)
        np.copyto(self._high[position], newest)
        return newest

    def fill_line(self, target: NDArray[np.float64], missing: int, keep: int) -> None:
        """A gap of ``missing`` samples before ``target``: append the last
        ``min(missing, keep)`` of them on the straight line from the newest sample to
        ``target`` (older ones would fall out of what the caller looks at anyway)."""
        last = self.newest.copy()
        step = (target - last) / (missing + 1)
        for j in range(max(1, missing - keep + 1), missing + 1):
            self.push(last + j * step)


class StreamingGL:
    """Streaming GL operator: several orders of one multichannel signal, fixed memory.

    ``push(x)`` appends sample ``x`` (shape ``(channels,)``) and returns
    ``D^{orders[i]} x`` for every order as a read-only ``(len(orders), channels)`` view of an
    internal buffer (overwritten by the next ``push``; copy it to keep it). The result equals
    :func:`gl_batch` with the same memory when the history starts from ``reset(0)``.

    Cost per sample: two row writes and one matrix product of ``(orders x N+1)`` by
    ``(N+1 x channels)``; no allocation.
    """

    def __init__(
        self,
        orders: float | Sequence[float],
        memory: int,
        period: float,
        channels: int = 3,
    ) -> None:
        """Build the operator.

        Args:
            orders: one order or a sequence of orders evaluated on the same history.
            memory: short memory ``N >= 1`` (past samples in the sum; window ``N + 1``).
            period: sampling period ``h`` in seconds (``h^-a`` scaling of eq. 24).
            channels: signal width (3 joints).

        Raises:
            FractionalOperatorError: on a bad order, memory, period or channel count.
        """
        order_list = [orders] if np.ndim(orders) == 0 else list(np.ravel(orders))
        if not order_list:
            raise FractionalOperatorError("orders must hold at least one order")
        self.orders: tuple[float, ...] = tuple(_check_order(a) for a in order_list)
        self.memory: int = _check_count(memory, "memory", 1)
        self.period: float = _check_period(period)
        self.channels: int = _check_count(channels, "channels", 1)
        window = self.memory + 1
        self._window = window
        # Row i holds the weights of order i, oldest sample first (reversed c_j), times h^-a.
        weights = np.empty((len(self.orders), window), dtype=np.float64)
        for row, a in enumerate(self.orders):
            weights[row] = gl_coefficients(a, window)[::-1] * self.period**-a
        self._weights = weights
        self._samples = SampleWindow(window, self.channels)
        self._result = np.zeros((len(self.orders), self.channels), dtype=np.float64)
        self._result_view = self._result.view()
        self._result_view.flags.writeable = False

    @property
    def window(self) -> int:
        """Samples in one evaluation window, ``memory + 1``."""
        return self._window

    @property
    def weights(self) -> NDArray[np.float64]:
        """Copy of the ``(orders x N+1)`` weight matrix, oldest sample first, h^-a included."""
        return self._weights.copy()

    def reset(self, fill: float | ArrayLike = 0.0) -> None:
        """Forget the history: every past sample becomes ``fill`` (scalar or ``(channels,)``).

        ``fill = 0`` puts the lower terminal at the next sample (the batch formula);
        ``fill = x0`` models a signal that sat at ``x0`` before the start.
        """
        value = np.asarray(fill, dtype=np.float64)
        if value.shape not in ((), (self.channels,)) or not np.all(np.isfinite(value)):
            raise FractionalOperatorError(
                f"fill must be a finite scalar or shape ({self.channels},), got {fill!r}"
            )
        self._samples.reset(value)
        self._result[:] = 0.0

    def push(self, sample: NDArray[np.float64]) -> NDArray[np.float64]:
        """Append one sample and return all orders' derivatives at it (read-only view).

        Raises:
            FractionalOperatorError: ``sample`` has the wrong shape (checked cheaply; NaN
                checks are the caller's business on the hot path).
        """
        if type(sample) is not np.ndarray or sample.shape != (self.channels,):
            sample = self._coerce(sample)
        np.dot(self._weights, self._samples.push(sample), out=self._result)
        return self._result_view

    def push_difference(
        self,
        minuend: NDArray[np.float64],
        subtrahend: NDArray[np.float64],
        *,
        missing: int = 0,
    ) -> NDArray[np.float64]:
        """Append the sample ``minuend - subtrahend`` (e.g. ``e = q_d - q``), computed in
        place in the history, and evaluate like :meth:`push`.

        ``missing``: samples of the grid that never arrived before this one (a gap of
        ``missing + 1`` periods); they are filled on the straight line from the newest
        sample to this one, so the fixed-``h`` weights of eq. 24 see every sample at its
        time (only the last ``window`` fills are written: older ones fall out of the
        memory anyway).

        Returns the stored sample (a view of the history row, valid until the next push);
        the derivatives are in :meth:`latest`. Shapes are the caller's responsibility.
        """
        samples = self._samples
        if missing > 0:
            samples.fill_line(np.subtract(minuend, subtrahend), missing, self._window)
        newest = samples.push_difference(minuend, subtrahend)
        np.dot(self._weights, samples.window, out=self._result)
        return newest

    def _coerce(self, sample: ArrayLike) -> NDArray[np.float64]:
        value = np.asarray(sample, dtype=np.float64)
        if value.shape != (self.channels,):
            raise FractionalOperatorError(
                f"sample must have shape ({self.channels},), got {value.shape}"
            )
        return value

    def latest(self) -> NDArray[np.float64]:
        """The derivatives computed by the last ``push`` (read-only view)."""
        return self._result_view
