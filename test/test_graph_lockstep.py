"""The lockstep graph over real DDS reproduces the headless run bit for bit (issue 4)."""

from __future__ import annotations

import numpy as np
import pytest
from graph_helpers import assert_graph_equals_headless, graph_arrays, run_lockstep_graph

from delta_experiment.headless import run_episode

STEPS = 1200
pytestmark = pytest.mark.nodes


@pytest.fixture(scope="module")
def graph_run(tmp_path_factory):
    return run_lockstep_graph(tmp_path_factory.mktemp("lockstep_logs"), range(70, 80), STEPS,
                              "scenario2")


def test_every_step_published_once_and_answered_once(graph_run) -> None:
    messages = graph_run.messages
    states, commands = messages["/joint_states"], messages["/effort_command"]
    assert sorted(states) == [k * 1_000_000 for k in range(STEPS + 1)]
    # The controller may also answer the final state, which the simulator no longer awaits
    # (a race with the shutdown), but never a step twice.
    answered = {k * 1_000_000 for k in range(STEPS)}
    assert answered <= set(commands) <= answered | {STEPS * 1_000_000}
    assert graph_run.counts["/joint_states"] == STEPS + 1
    assert graph_run.counts["/effort_command"] == len(commands)


def test_lockstep_equals_headless(graph_run) -> None:
    record = run_episode("tdcfos", "scenario2", max_steps=STEPS)
    assert_graph_equals_headless(graph_arrays(graph_run, STEPS), record)
    # The run moved: the comparison is not between two robots at rest.
    assert np.ptp(record.q, axis=0).max() > 0.05
