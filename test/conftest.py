"""Shared fixtures: the quick subset stays process-free, and the bag tests' fixtures.

``./run.sh test -m "not nodes and not slow"`` is the developer's quick loop: a test that
starts a process (a node, a console script, a child of any kind) is marked ``nodes``; one
that takes more than about 20 s (its module fixture included) ``slow``. The first rule is
enforced: a test without the ``nodes`` mark that starts a process fails, naming it.
"""

from __future__ import annotations

import multiprocessing.process
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support.broken import BrokenInput, make_broken_inputs

from delta_common.config import fastdds_profile_env
from delta_common.processes import lease_domain_id


@pytest.fixture(autouse=True)
def _processes_only_in_tests_marked_nodes(request: pytest.FixtureRequest,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    if request.node.get_closest_marker("nodes") is not None:
        return

    def refuse(*_args: Any, **_kwargs: Any) -> None:
        raise AssertionError(f"{request.node.nodeid} starts a process: mark it "
                             "@pytest.mark.nodes (it is then left out of the quick subset)")

    monkeypatch.setattr(subprocess.Popen, "__init__", refuse)
    monkeypatch.setattr(multiprocessing.process.BaseProcess, "start", refuse)


@pytest.fixture(scope="session")
def broken(tmp_path_factory: pytest.TempPathFactory) -> list[BrokenInput]:
    """Every broken bag input (support/broken.py), written once per session (the tests
    only read them: the analysis and the replay must reject each)."""
    return make_broken_inputs(Path(tmp_path_factory.mktemp("broken")))


@pytest.fixture(scope="module")
def bag_domain() -> Iterator[int]:
    """A leased ROS domain for the recorder and replay node tests (50-59)."""
    with lease_domain_id(range(50, 60)) as domain_id:
        yield domain_id


@pytest.fixture(scope="module")
def dds_env() -> dict[str, str]:
    """The graph's Fast DDS profile (large shared memory) for the recorder, the replay and
    the traffic, so that the load other tests put on this 2-core machine cannot make DDS
    drop messages (docs/rosbags.md shows the loss without it)."""
    return fastdds_profile_env()
