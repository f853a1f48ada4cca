"""The benchmarks, in one place: they print and write figures; no test asserts on them.

* :mod:`delta_bench.suite`: ``delta_bench`` / ``./run.sh bench``, the benchmark suite
  (headless, controller, graph, realtime, recorder, analysis; docs/benchmarks.md);
* :mod:`delta_bench.transport`: executor and transport variants of the lockstep ping-pong
  (docs/executor.md);
* :mod:`delta_bench.recorder`, :mod:`delta_bench.analysis`: recorder loss and analysis time
  (docs/rosbags.md);
* :mod:`delta_bench.perf_profile`: where the graph's CPU goes (py-spy, perf);
* :mod:`delta_bench.soak_memory`: memory over a long realtime run (docs/reliability.md);
* :mod:`delta_bench.can_sync`: the realtime CAN chain between two processes
  (docs/can_bridge.md);
* :mod:`delta_bench.command_delay`: how much command delay TDCFOS tolerates, headless
  (docs/can_bridge.md);
* :mod:`delta_bench.law_step`: the control law's cost per step (the suite's ``controller``
  section).

Run each with ``.venv/bin/python -m delta_bench.<module> --help``. The runtime packages
never import this one; benchmarks that need synthetic bags take them from the test
fixtures of the checkout (:mod:`delta_bench.fixtures`).
"""
