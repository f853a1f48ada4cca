"""``delta_bench``: benchmark figures of the 1 kHz loop, printed and written as JSON.

Sections (``--only`` picks some): ``headless`` (plant + controller steps per second, no
DDS), ``controller`` (law step cost against GL memory). The graph, realtime, recorder and
analysis sections are added by the performance work (issue 7).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def bench_headless(args: argparse.Namespace) -> dict[str, Any]:
    """Steps per second of the headless loop (PyBullet plant + law), per law."""
    from delta_experiment.headless import run_episode

    out: dict[str, Any] = {}
    for law in ("tdcfos", "tdcios", "tdc"):
        best = 0.0
        for _ in range(args.repeats):
            record = run_episode(law, "scenario1", max_steps=args.steps)
            best = max(best, record.steps_per_second)
        out[law] = {"steps_per_second": best, "real_time_factor": best / 1000.0}
        print(f"headless {law:7s}: {best:8.0f} steps/s ({best / 1000:.1f}x real time)",
              flush=True)
    return out


def bench_controller(args: argparse.Namespace) -> dict[str, Any]:
    """Microseconds per law step against the GL memory length."""
    from delta_control.laws import benchmark_step

    out: dict[str, Any] = {}
    for law in ("tdcfos", "tdcios", "tdc"):
        for memory in (100, 1000, 10000):
            us = benchmark_step(law, memory, steps=3000, repeats=args.repeats)
            out[f"{law}_{memory}"] = {"law": law, "memory": memory, "us_per_step": us}
            print(f"controller {law:7s} memory {memory:6d}: {us:6.1f} us/step", flush=True)
    return out


SECTIONS: dict[str, Callable[[argparse.Namespace], dict[str, Any]]] = {
    "headless": bench_headless,
    "controller": bench_controller,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="delta_bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="+", choices=sorted(SECTIONS), default=None)
    parser.add_argument("--steps", type=int, default=2500, help="steps per headless run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default="runs/bench.json", help="where to write the figures")
    args = parser.parse_args(argv)
    figures: dict[str, Any] = {
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
    }
    for name in args.only or list(SECTIONS):
        figures[name] = SECTIONS[name](args)
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(figures, indent=2))
    print(f"figures written to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
