"""A graph that stays up across episodes, one process per node or composed (issue 16).

One runner call per layout runs three episodes through the same nodes: the law switched by
a parameter set (TDCFOS -> TDCIOS with ė = q̇_d − q̇ -> TDCFOS again), the scenario by a
parameter, the simulator reset by its service. Each episode has its own bag, and every
bag holds what the headless loop computes for that (scenario, law) to 1e-9: the composed
graph, the multi-process graph and the headless loop agree.
"""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from delta_bag.analysis import load_run
from delta_common.config import fastdds_profile_env
from delta_common.processes import lease_domain_id
from delta_experiment.graph import Episode, node_priorities, run_episodes
from delta_experiment.headless import run_episode
from delta_experiment.variants import variant

pytestmark = [pytest.mark.nodes, pytest.mark.slow]
STEPS = 300
EPISODES = (("scenario1", "tdcfos"), ("scenario1", "tdcios_rv"), ("scenario2", "tdcfos"))


def _run(tmp_path, composed: bool) -> tuple[list[Episode], dict[str, float]]:
    run_dir = tmp_path / ("composed" if composed else "processes")
    run_dir.mkdir()
    episodes = [Episode(s, law, STEPS, run_dir / "bags" / f"{s}_{law}") for s, law in EPISODES]
    env = fastdds_profile_env()
    with lease_domain_id(range(60, 70)) as domain:
        walls = run_episodes(domain, episodes, run_dir, env, node_priorities("auto"),
                             visualizer=False, composed=composed)
    return episodes, walls


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("persistent")
    return {layout: _run(tmp, layout == "composed") for layout in ("processes", "composed")}


@pytest.fixture(scope="module")
def headless():
    return {(s, law): run_episode(variant(law).law, s, params=variant(law).params(),
                                  max_steps=STEPS + 1) for s, law in EPISODES}


@pytest.mark.parametrize("layout", ["processes", "composed"])
def test_every_episode_through_the_same_processes_one_bag_each(runs, layout) -> None:
    episodes, _walls = runs[layout]
    run_dir = episodes[0].bag.parent.parent
    logs = sorted(p.name for p in (run_dir / "logs").iterdir())
    # Started once: one log per process, not one per episode.
    assert logs == (["graph.log"] if layout == "composed" else
                    ["controller.log", "recorder.log", "simulator.log", "trajectory.log"])
    text = "".join((run_dir / "logs" / name).read_text() for name in logs)
    assert text.count("lockstep: starting") == len(EPISODES)
    assert "law tdcios set" in text and text.count("law tdcfos set") == 1
    for episode in episodes:
        with AnyReader([episode.bag]) as reader:
            counts = {c.topic: c.msgcount for c in reader.connections}
        # Every state of the episode (and the final one), each answered once, nothing of
        # another episode.
        assert counts["/joint_states"] == STEPS + 1, (episode, counts)
        assert counts["/effort_command"] == STEPS + 1, (episode, counts)
        assert counts["/reference"] == STEPS + 1 + 20, (episode, counts)  # 20 ahead
        series = load_run(episode.bag)
        assert (series.scenario, series.law) == (episode.scenario, episode.law)


def test_composed_equals_processes_equals_headless(runs, headless) -> None:
    bags = {layout: {(e.scenario, e.law): load_run(e.bag) for e in runs[layout][0]}
            for layout in runs}
    for key, record in headless.items():
        processes, composed = bags["processes"][key], bags["composed"][key]
        n = STEPS + 1
        assert processes.q.shape == composed.q.shape == (n, 3)
        assert np.abs(processes.q - record.q[:n]).max() < 1e-9, key
        assert np.abs(composed.q - record.q[:n]).max() < 1e-9, key
        assert np.abs(composed.q - processes.q).max() < 1e-9, key
        for series in (processes, composed):
            assert np.array_equal(series.torque_stamps_ns, np.arange(n) * 1_000_000), key
            assert np.abs(series.torque - record.tau[:n]).max() < 1e-9, key
        # The episodes differ: the switch took effect (not the same run three times).
        assert np.ptp(record.q, axis=0).max() > 1e-3
    fos = headless[("scenario1", "tdcfos")]
    rv = headless[("scenario1", "tdcios_rv")]
    assert np.abs(fos.tau - rv.tau).max() > 1e-3
