"""Analysis benchmark: time ``delta_analyze`` on a 60 s bag of the full graph at 1 kHz.

Generates the bag with the synthetic-bag fixture (``test/support/synthetic.py``: 7 topics at
1 kHz + /diagnostics at 10 Hz, 420 600 messages, MCAP; optionally sqlite3 too), then
times, best and median of
``--repeat`` runs: the analysis in-process (open, read, decode, pair, metrics, tables),
the figures, and the whole console script in a fresh process (Python start-up and
imports included). Wall and CPU time are both printed: on a shared machine the wall time
is noisy, the CPU time less so.

    .venv/bin/python -m delta_bench.analysis [--duration 60] [--repeat 5] [--sqlite]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from delta_bag.analysis import analyse, markdown_report
from delta_bag.figures import write_figures
from delta_bench.fixtures import fixture

synthetic = fixture("synthetic")
make_run, write_run_bag = synthetic.make_run, synthetic.write_run_bag


def timed(fn, repeat: int) -> tuple[list[float], list[float], object]:
    walls, cpus, result = [], [], None
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return walls, cpus, result


def show(name: str, walls: list[float], cpus: list[float]) -> None:
    print(f"  {name:34s} wall best {min(walls):6.3f} s  median {statistics.median(walls):6.3f} s"
          f"   CPU best {min(cpus):6.3f} s")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--sqlite", action="store_true", help="also a sqlite3 bag")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_analysis_"))
    try:
        storages = ["mcap"] + (["sqlite3"] if args.sqlite else [])
        for storage in storages:
            bag = work / f"scenario1_tdcfos_{storage}"
            t0 = time.perf_counter()
            write_run_bag(bag, make_run(args.duration, chatter=0.02), storage=storage)
            size = sum(p.stat().st_size for p in bag.iterdir()) / 1e6
            print(f"{storage}: {args.duration:g} s bag, {size:.0f} MB, written in "
                  f"{time.perf_counter() - t0:.1f} s")
            walls, cpus, tables = timed(lambda b=bag: analyse([b]), args.repeat)
            show("analysis (tables, in-process)", walls, cpus)
            markdown_report(tables)
            out = work / "figures"
            walls, cpus, _ = timed(lambda t=tables, o=out: write_figures(t, o),
                                   max(1, args.repeat // 2))
            show("figures (4 PNG)", walls, cpus)
            cli = []
            for _ in range(max(1, args.repeat // 2)):
                w0 = time.perf_counter()
                result = subprocess.run([sys.executable, "-m", "delta_bag.analyze", str(bag),
                                         "--no-figures"], capture_output=True, check=False)
                cli.append(time.perf_counter() - w0)
                assert result.returncode == 0, result.stderr
            print(f"  {'delta_analyze BAG (new process)':34s} wall best {min(cli):6.3f} s  "
                  f"median {statistics.median(cli):6.3f} s")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
