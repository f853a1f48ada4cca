"""The control law's cost per step: ``python -m delta_bench.law_step [--memory N ...]``.

:func:`benchmark_step` times ``law.step`` alone, as a node at 1 kHz calls it; the suite's
``controller`` section (:mod:`delta_bench.suite`) reports it. No rclpy import here.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence

import numpy as np

from delta_control.laws import LAW_NAMES, ControllerParams, make_law


def benchmark_step(
    law_name: str,
    memory: int,
    steps: int = 5000,
    repeats: int = 3,
    params: ControllerParams | None = None,
) -> float:
    """Microseconds per ``law.step`` at GL memory ``memory`` (best mean of ``repeats`` runs).

    Inputs are precomputed (a 1 Hz sinusoidal reference and a lagging, quantised measured
    position) so that only ``step`` is timed, as a node at 1 kHz would call it.
    """
    if steps < 1 or repeats < 1:
        raise ValueError("steps and repeats must be >= 1")
    base = params if params is not None else ControllerParams.from_ros_params_file()
    law = make_law(law_name, base.replace(gl_memory=memory))
    h = base.sampling_period
    t = np.arange(steps)[:, None] * h
    phase = np.array([0.0, 2.0, 4.0])
    omega = 2.0 * np.pi
    q_d = 1.0 + 0.2 * np.sin(omega * t + phase)
    qd_d = 0.2 * omega * np.cos(omega * t + phase)
    qdd_d = -0.2 * omega**2 * np.sin(omega * t + phase)
    resolution = 2.0 * np.pi / 49152.0
    q_meas = np.round((1.0 + 0.2 * np.sin(omega * (t - 0.002) + phase)) / resolution)
    q_meas *= resolution
    rows = [(q_meas[k], q_d[k], qd_d[k], qdd_d[k]) for k in range(steps)]
    best = math.inf
    for _ in range(repeats):
        law.reset(q_meas[0])
        start = time.perf_counter()
        for q, qd, qv, qa in rows:
            law.step(q, qd, qv, qa)
        best = min(best, (time.perf_counter() - start) / steps * 1e6)
    return best


def main(argv: Sequence[str] | None = None) -> int:
    """Print the µs per step of each law at each GL memory."""
    parser = argparse.ArgumentParser(prog="python -m delta_bench.law_step",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--laws", nargs="+", default=list(LAW_NAMES), choices=LAW_NAMES)
    parser.add_argument("--memory", nargs="+", type=int, default=[100, 1000, 10000])
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    for law in args.laws:
        for memory in args.memory:
            us = benchmark_step(law, memory, steps=args.steps, repeats=args.repeats)
            print(f"{law:8s} GL memory {memory:6d}: {us:7.2f} µs per step "
                  f"(best mean of {args.repeats} runs of {args.steps} steps)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
