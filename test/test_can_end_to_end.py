"""Issue 17, item 6: TDCFOS through the CANopen bridge, end to end.

Three processes over DDS, as a user starts them: the REAL controller node (TDCFOS,
``mode:=realtime``, SCHED_FIFO where permitted), the trajectory node (scenario 1), and
``delta_can_bridge`` with ``virtual_drives:=true``: three simulated CiA 402 drives
(canopen ``LocalNode``s behind the PyBullet plant) hosted in the bridge's process on
python-can's ``virtual`` bus. SYNC, RPDOs, TPDOs, heartbeat, SDO configuration and the CiA
402 state machine run as CAN frames through python-can and canopen; the controller decodes
the bridge's ``/joint_states`` (its efforts included, which its TDE takes as the applied
torque) and answers on ``/effort_command`` as it would the simulator's.

The bridge runs ``sync_pacing:=command`` (``delta_bench.can_end_to_end.PACED``): each SYNC
waits for the command answering the previous sample (the lockstep simulator's timing, over
CAN), and while the drives enable and soft-start, for their TPDOs of the previous SYNC; the
first SYNC waits for the controller, the trajectory and this listener, and the soft start
puts the arms back on the path start after the drives enabled. Plant time is the SYNC
count, so the run is the same whatever the load: RMSE norm 1.667e-4 rad in every run seen
(load average 1.8-6.7, six busy loops beside included). On the wall clock
(``sync_pacing:=wall_clock``) it is not: the state-to-command round trip through this one
Python process (PyBullet, the drives, canopen, DDS) takes about 2.4 ms (p50) on this 2-core
VM, more than the 1 ms period, and the paper-gain law does not tolerate it
(docs/can_bridge.md, "End to end"; ``python -m delta_bench.can_end_to_end`` runs both, and
the realtime simulator graph).

The test pairs ``/joint_states`` and ``/reference`` by stamp over the scenario and asks
for an RMSE norm within 5x the simulator graph's (the lockstep graph, which equals the
headless run: test_graph_lockstep.py), no trip, and a checked stop at the end.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from delta_bench.can_end_to_end import PACED, SCENARIO, run_bridge_graph
from delta_common.processes import lease_domain_id
from delta_experiment.headless import run_episode

#: 11-20 s on this 2-core VM (the lockstep reference episode included), more under load: slow.
pytestmark = [pytest.mark.nodes, pytest.mark.slow]

#: The acceptance bound: RMSE norm within this factor of the simulator graph's.
RMSE_FACTOR = 5.0


def test_tdcfos_tracks_scenario1_through_the_bridge(tmp_path: Path) -> None:
    lockstep = run_episode("tdcfos", SCENARIO)  # = the lockstep simulator graph
    steps = len(lockstep.t)
    load = os.getloadavg()[0]
    with lease_domain_id(range(60, 70)) as domain:
        run = run_bridge_graph(domain, tmp_path, steps, extra=PACED)
    metrics, values = run.metrics, run.diagnostics
    print(f"\nload average {load:.1f} -> {os.getloadavg()[0]:.1f}; RMSE norm: simulator "
          f"(lockstep) {lockstep.metrics.rmse_norm:.3e}, bridge {metrics.rmse_norm:.3e} rad "
          f"(per joint {np.round(metrics.rmse, 7).tolist()}), MAE {metrics.mae_max:.3e}; "
          f"{run.paired} of {steps} slots paired; " + ", ".join(
              f"{k} {values.get(k)}" for k in ("SYNC rate [Hz]", "SYNC pacing timeouts",
                                              "latency p50 [us]", "commands clamped",
                                              "trips")))
    assert values["trips"] == "0", values
    assert "TRIP" not in run.log, run.log[-3000:]
    assert "stop on exit confirmed by SDO" in run.log, run.log[-3000:]
    # (the test's own listener may miss samples on a loaded machine: not the bridge's)
    assert run.paired >= 0.5 * steps, f"{run.paired} of {steps} slots paired"
    assert np.all(np.ptp(run.q_d, axis=0) > 0.1)  # the robot really moved along the path
    assert metrics.rmse_norm < RMSE_FACTOR * lockstep.metrics.rmse_norm, (
        metrics.rmse_norm, lockstep.metrics.rmse_norm)
