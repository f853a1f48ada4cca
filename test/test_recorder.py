"""Recorder: the ROS-free writer core, crash recovery, and the node over DDS at 1 kHz."""

from __future__ import annotations

import errno
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime as T
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from delta_bag import topics as graph
from delta_bag.bagio import open_bag
from delta_bag.errors import RecorderError, UnclosedBagError
from delta_bag.recorder import BagRecorder
from delta_bag.recover import recover_bag, salvage_mcap, salvage_sqlite
from delta_common.cdr import decode_columns
from delta_common.processes import ProcessSet

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
QOS = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE,
          T(0, 0), T(0, 0), QosLiveliness.AUTOMATIC, T(0, 0), False)
PY = sys.executable


def joint_state_bytes(k: int) -> bytes:
    """A serialized JointState of step k (stamp k ms)."""
    js = TYPESTORE.types["sensor_msgs/msg/JointState"]
    header = TYPESTORE.types["std_msgs/msg/Header"]
    stamp = TYPESTORE.types["builtin_interfaces/msg/Time"]
    sec, ns = divmod(k * 1_000_000, 1_000_000_000)
    msg = js(header=header(stamp=stamp(sec=sec, nanosec=ns), frame_id=""),
             name=list(graph.JOINT_NAMES), position=np.array([k * 1e-3, 0.0, 0.0]),
             velocity=np.zeros(3), effort=np.zeros(3))
    return bytes(TYPESTORE.serialize_cdr(msg, "sensor_msgs/msg/JointState"))


def clock_bytes(k: int) -> bytes:
    clock = TYPESTORE.types["rosgraph_msgs/msg/Clock"]
    stamp = TYPESTORE.types["builtin_interfaces/msg/Time"]
    sec, ns = divmod(k * 1_000_000, 1_000_000_000)
    return bytes(TYPESTORE.serialize_cdr(clock(clock=stamp(sec=sec, nanosec=ns)),
                                         "rosgraph_msgs/msg/Clock"))


def steps_of(bag_path: Path, topic: str = graph.JOINT_STATES) -> np.ndarray:
    """Step indices (stamp / 1 ms) of ``topic`` in the bag, in bag order."""
    with open_bag(bag_path) as bag:
        raw = bag.read_raw([topic])[topic]
        if topic == graph.CONTROLLER_STATE:
            cols = decode_columns(raw.data, raw.msgtype, bag.typestore, ["data"])
            return cols.numeric["data"][:, 0].astype(np.int64)
        prefix = "clock." if topic == graph.CLOCK else "header.stamp."
        cols = decode_columns(raw.data, raw.msgtype, bag.typestore,
                              [prefix + "sec", prefix + "nanosec"])
    ns = cols.numeric[prefix + "sec"].astype(np.int64) * 10**9 + cols.numeric[prefix + "nanosec"]
    return ns // 1_000_000


def assert_gap_free(steps: np.ndarray) -> None:
    assert steps.size > 0
    assert np.array_equal(steps, np.arange(steps[0], steps[0] + steps.size)), "gap or reorder"


def wait_for(predicate, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


# -- ROS-free core ---------------------------------------------------------------------------
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_core_writes_every_message_with_types_qos_and_custom_data(tmp_path, storage):
    bag = tmp_path / "run"
    rec = BagRecorder(bag, storage=storage, custom_data={graph.META_LAW: "tdcfos"}).open()
    rec.add_topic(graph.JOINT_STATES, graph.JOINT_STATE_TYPE, [QOS])
    rec.add_topic(graph.CLOCK, graph.CLOCK_TYPE)
    for k in range(3000):
        rec.write(graph.CLOCK, k * 1_000_000, clock_bytes(k))
        rec.write(graph.JOINT_STATES, k * 1_000_000, joint_state_bytes(k))
    stats = rec.close()
    assert stats.written == {graph.JOINT_STATES: 3000, graph.CLOCK: 3000}
    with Reader(bag) as reader:  # plain rosbags, as any rosbag2 tool would
        assert reader.message_count == 6000
        topics = {c.topic: c for c in reader.connections}
        assert topics[graph.JOINT_STATES].msgtype == graph.JOINT_STATE_TYPE
        assert topics[graph.JOINT_STATES].ext.offered_qos_profiles == [QOS]
        assert topics[graph.CLOCK].msgtype == graph.CLOCK_TYPE
        first = next(reader.messages([topics[graph.JOINT_STATES]]))
        assert first[2] == joint_state_bytes(0)  # bytes untouched
    assert open_bag(bag).custom_data[graph.META_LAW] == "tdcfos"
    assert_gap_free(steps_of(bag))


def test_core_in_the_callers_thread_flushes_every_flush_every_messages(tmp_path):
    """``threaded=False`` (the composed recorder) with ``flush_every``: a chunk is closed
    each time that many messages came since the last flush, whatever the time, so no flush
    (whose cost grows with the chunk) holds the shared thread for long; nothing is lost."""
    bag = tmp_path / "chunks"
    with pytest.raises(RecorderError, match="flush_every"):
        BagRecorder(bag, threaded=False, flush_every=0)
    rec = BagRecorder(bag, threaded=False, flush_interval_s=3600.0, flush_every=100)
    rec.open()
    rec.add_topic(graph.JOINT_STATES, "sensor_msgs/msg/JointState", [QOS])
    flushes = []
    for batch in range(7):
        rec.write_batch([(graph.JOINT_STATES, k, joint_state_bytes(k))
                         for k in range(batch * 50, batch * 50 + 50)])
        flushes.append(rec.stats.flushes)
    assert flushes == [0, 1, 1, 2, 2, 3, 3]
    rec.close()
    assert_gap_free(steps_of(bag))
    assert steps_of(bag).size == 350


def test_core_refuses_to_overwrite_and_reports_unwritable_folders(tmp_path):
    existing = tmp_path / "bag"
    existing.mkdir()
    (existing / "keep.txt").write_text("precious")
    with pytest.raises(RecorderError, match="exists already"):
        BagRecorder(existing).open()
    assert (existing / "keep.txt").read_text() == "precious"
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(RecorderError, match="refusing to overwrite"):
        BagRecorder(a_file).open()
    with pytest.raises(RecorderError, match="cannot"):
        BagRecorder(a_file / "sub" / "bag").open()
    with pytest.raises(RecorderError, match="unknown storage"):
        BagRecorder(tmp_path / "x", storage="rosbag1")
    rec = BagRecorder(tmp_path / "y").open()
    with pytest.raises(RecorderError, match="not a ROS 2 Jazzy type"):
        rec.add_topic("/x", "my_pkg/msg/Custom")
    rec.close()


def test_core_write_error_is_reported_once_and_flushed_data_survives(tmp_path, monkeypatch):
    bag = tmp_path / "bag"
    rec = BagRecorder(bag, flush_interval_s=0.05).open()
    rec.add_topic(graph.JOINT_STATES, graph.JOINT_STATE_TYPE)
    for k in range(100):
        rec.write(graph.JOINT_STATES, k, joint_state_bytes(k))
    wait_for(lambda: rec.stats.flushes >= 2 and rec.stats.written[graph.JOINT_STATES] == 100)

    def full(*_args, **_kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(rec._writer, "write", full)
    for k in range(100, 150):
        rec.write(graph.JOINT_STATES, k, joint_state_bytes(k))
    wait_for(lambda: rec.error is not None)
    assert "disk full" in str(rec.error)
    with pytest.raises(RecorderError, match="disk full"):
        rec.close()
    assert rec.stats.dropped_after_error == 49
    recovered = recover_bag(bag)
    assert recovered.messages == 100
    assert_gap_free(steps_of(bag))


@pytest.mark.nodes
def test_core_real_full_disk_on_a_tiny_tmpfs(tmp_path):
    mount = tmp_path / "tiny"
    mount.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)],
                            capture_output=True, check=False)
    if result.returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        rec = BagRecorder(mount / "bag", flush_interval_s=0.02).open()
        rec.add_topic(graph.JOINT_STATES, graph.JOINT_STATE_TYPE)
        for k in range(20000):  # ~3 MB, far beyond 256 kB
            rec.write(graph.JOINT_STATES, k, joint_state_bytes(k % 100))
        with pytest.raises(RecorderError, match="disk full"):
            rec.close()
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_flushed_data_of_a_killed_recorder_is_recovered(tmp_path, storage):
    bag = tmp_path / "bag"
    rec = BagRecorder(bag, storage=storage, flush_interval_s=0.05).open()
    rec.add_topic(graph.JOINT_STATES, graph.JOINT_STATE_TYPE, [QOS])
    for k in range(500):
        rec.write(graph.JOINT_STATES, k * 1_000_000, joint_state_bytes(k))
    flushes = rec.stats.flushes
    wait_for(lambda: rec.stats.written[graph.JOINT_STATES] == 500
             and rec.stats.flushes >= flushes + 2)
    # What a SIGKILL leaves on disk now: a copy of the files of the still-open bag.
    crashed = tmp_path / "crashed"
    shutil.copytree(bag, crashed)
    rec.close()
    assert not (crashed / "metadata.yaml").exists()
    with pytest.raises(UnclosedBagError, match=r"delta_bag\.recover"):
        open_bag(crashed)
    storage_file = next(crashed.iterdir())
    found = salvage_mcap(storage_file) if storage == "mcap" else salvage_sqlite(storage_file)
    assert len(found.messages) == 500
    result = recover_bag(crashed)
    assert result.messages == 500 and result.original is not None
    with Reader(crashed) as reader:
        assert reader.message_count == 500
        assert reader.connections[0].ext.offered_qos_profiles == [QOS]
    assert_gap_free(steps_of(crashed))


def test_recover_stops_at_a_truncated_chunk_and_keeps_the_complete_ones(tmp_path):
    bag = tmp_path / "bag"
    rec = BagRecorder(bag, flush_interval_s=0.05).open()
    rec.add_topic(graph.JOINT_STATES, graph.JOINT_STATE_TYPE)
    for k in range(300):
        rec.write(graph.JOINT_STATES, k, joint_state_bytes(k))
    wait_for(lambda: rec.stats.written[graph.JOINT_STATES] == 300 and rec.stats.flushes >= 2)
    crashed = tmp_path / "crashed"
    shutil.copytree(bag, crashed)
    size_300 = (crashed / "bag.mcap").stat().st_size
    for k in range(300, 600):
        rec.write(graph.JOINT_STATES, k, joint_state_bytes(k))
    wait_for(lambda: rec.stats.written[graph.JOINT_STATES] == 600 and rec.stats.flushes >= 4)
    rec.close()
    # A file cut in the middle of the second chunk (a kill during write()).
    data = (bag / "bag.mcap").read_bytes()
    (crashed / "bag.mcap").write_bytes(data[: size_300 + 5000])
    result = recover_bag(crashed, discard_original=True)
    assert result.messages == 300 and "truncated" in result.stopped_at
    assert_gap_free(steps_of(crashed))
    assert sorted(p.name for p in crashed.iterdir()) == ["crashed.mcap", "metadata.yaml"]


# -- the node over DDS -------------------------------------------------------------------------
def recorder_argv(bag: Path, *params: str) -> list[str]:
    argv = [PY, "-m", "delta_bag.recorder_node", "--ros-args", "-p", f"bag_path:={bag}"]
    for p in params:
        argv += ["-p", p]
    return argv


def traffic_argv(*args: str) -> list[str]:
    return [PY, str(Path(__file__).parent / "support" / "traffic.py"), *args]


def published(proc) -> dict[str, int]:
    line = [ln for ln in proc.read_log().splitlines() if ln.startswith("{")][-1]
    report = json.loads(line)
    assert report["matched"], "traffic never saw the recorder"
    return report["published"]


def bag_counts(bag: Path) -> dict[str, int]:
    with open_bag(bag) as b:
        return {t: i.count for t, i in b.topics.items()}


@pytest.mark.nodes
def test_node_records_1khz_realtime_without_loss_and_stops_on_sigint(tmp_path, bag_domain, dds_env):
    bag = tmp_path / "rt"
    with ProcessSet(bag_domain, tmp_path / "logs", extra_env=dds_env) as procs:
        rec = procs.start("recorder", recorder_argv(bag, "scenario:=scenario1", "law:=tdcfos"))
        traffic = procs.start("traffic", traffic_argv("--duration", "2"))
        assert traffic.wait(40) == 0, traffic.read_log()
        counts = published(traffic)
        rec.send_signal(signal.SIGINT)
        assert rec.wait(15) == 0, rec.read_log()
    assert all(n == 2000 for n in counts.values())
    in_bag = bag_counts(bag)
    for topic, n in counts.items():
        assert in_bag[topic] == n, (topic, in_bag[topic], n, steps_of(bag, topic)[[0, -1]])
    assert in_bag[graph.DIAGNOSTICS] >= 1  # the recorder's own diagnostics
    for topic in (graph.JOINT_STATES, graph.REFERENCE, graph.CONTROLLER_STATE, graph.CLOCK):
        assert_gap_free(steps_of(bag, topic))
    with open_bag(bag) as b:
        assert b.custom_data[graph.META_SCENARIO] == "scenario1"
        assert b.topics[graph.JOINT_STATES].qos[0].reliability == QosReliability.RELIABLE


@pytest.mark.nodes
def test_node_adapts_to_a_best_effort_publisher_that_joins_later(tmp_path, bag_domain, dds_env):
    """A best-effort publisher joining a topic the recorder already takes reliably is
    recorded too: its publisher count changed, so the next graph poll (0.5 s) reads the
    topic's QoS again and adds a best-effort subscription (``poll_graph`` reads a topic's
    QoS only then, or in its turn, one topic per poll). The late publisher waits at most
    2 s for a match: the turn alone would reach /joint_states within 6 s (12 topics)."""
    bag = tmp_path / "late"
    topics = [graph.JOINT_STATES]
    with ProcessSet(bag_domain, tmp_path / "logs", extra_env=dds_env) as procs:
        rec = procs.start("recorder", recorder_argv(bag))
        first = procs.start("reliable", traffic_argv("--duration", "4", "--topics", *topics))
        time.sleep(1.5)  # the recorder subscribed (reliable) and records the first one
        late = procs.start("best_effort", traffic_argv(
            "--duration", "1", "--topics", *topics, "--best-effort",
            "--wait-subscribers", "2", "--settle", "0.2"))
        assert late.wait(40) == 0, late.read_log()
        assert first.wait(40) == 0, first.read_log()
        counts_first, counts_late = published(first), published(late)
        rec.send_signal(signal.SIGINT)
        assert rec.wait(15) == 0, rec.read_log()
    assert "adding a best_effort volatile subscription" in rec.read_log(), rec.read_log()
    in_bag = bag_counts(bag)[graph.JOINT_STATES]
    both = counts_first[graph.JOINT_STATES] + counts_late[graph.JOINT_STATES]
    assert counts_late[graph.JOINT_STATES] == 1000
    # Every sample of both (the first one's again through the new subscription too: the
    # old reliable one is kept), none of the late one lost.
    assert in_bag >= both, (in_bag, counts_first, counts_late)


@pytest.mark.nodes
def test_node_lockstep_sim_time_sqlite_best_effort(tmp_path, bag_domain, dds_env):
    bag = tmp_path / "ls"
    with ProcessSet(bag_domain, tmp_path / "logs", extra_env=dds_env) as procs:
        rec = procs.start("recorder", recorder_argv(bag, "storage:=sqlite3",
                                                    "use_sim_time:=true"))
        traffic = procs.start("traffic", traffic_argv(
            "--duration", "2", "--mode", "lockstep", "--rate-factor", "2",
            "--topics", graph.CLOCK, graph.JOINT_STATES, graph.PLATFORM_POSE,
            "--best-effort"))
        assert traffic.wait(40) == 0, traffic.read_log()
        counts = published(traffic)
        rec.send_signal(signal.SIGTERM)
        assert rec.wait(15) == 0, rec.read_log()
    in_bag = bag_counts(bag)
    assert (bag / "ls.db3").exists()
    for topic, n in counts.items():
        assert in_bag[topic] == n == 2000, (topic, in_bag[topic], n)
    with open_bag(bag) as b:
        assert b.topics[graph.JOINT_STATES].qos[0].reliability == QosReliability.BEST_EFFORT
        stamps = b.read_raw([graph.JOINT_STATES])[graph.JOINT_STATES].timestamps
    # Bag time is sim time (/clock), not the wall clock: within the 2 s of the run.
    assert stamps.min() >= 0 and stamps.max() <= 2_000_000_000
    assert np.all(np.diff(stamps) >= 0)
    # The recorder takes in 10 ms batches, yet each sample keeps the /clock time current
    # when it arrived: /clock t_k is published just before /joint_states t_k, so the bag
    # time of state k is t_k, never later (with the newest clock of the batch it would be
    # up to ~10 steps later, for most states). The two topics' readers stamp their
    # receptions apart, so a state may come in before its clock, and carry an earlier
    # clock: on an idle machine 8 of 2000 by one step; under a load average of 12-17 some
    # by up to 18 steps, so only "never later" and "mostly on time" are asserted.
    lag = steps_of(bag, graph.JOINT_STATES) * 1_000_000 - stamps
    assert lag.min() >= 0, np.unique(lag)
    assert np.count_nonzero(lag) <= 0.25 * lag.size, np.count_nonzero(lag)


#: Issue 8 item 4 asks for at least 20 stops (SIGINT and SIGTERM alternating).
STOPS_AT_RANDOM_MOMENTS = 20
#: The stop sent right after the start (during the start-up, before any bag).
FIRST_STARTUP_STOP = 3


@pytest.mark.slow
@pytest.mark.nodes
def test_node_sigint_sigterm_at_random_moments_leave_gap_free_bags(tmp_path, bag_domain, dds_env):
    rng = random.Random(5)
    recorded = 0
    with ProcessSet(bag_domain, tmp_path / "logs", extra_env=dds_env) as procs:
        traffic = procs.start("traffic", traffic_argv("--duration", "300",
                                                      "--wait-subscribers", "30"))
        for i in range(STOPS_AT_RANDOM_MOMENTS):
            bag = tmp_path / f"stop{i}"
            rec = procs.start(f"recorder{i}", recorder_argv(bag))
            if i % 4 == 3:  # a quarter of the stops at any moment, start-up included
                delay = rng.uniform(0.0, 3.0)
                # The first of them at once: it surely comes during the start-up (the
                # child holds it pending until its stop state is installed, before the
                # bag is opened), so a recorder that crashes there always fails the test.
                time.sleep(0.0 if i == FIRST_STARTUP_STOP else delay)
            else:  # the others at a random moment of the recording itself
                wait_for(lambda rec=rec: "recording into" in rec.read_log(), 60)
                time.sleep(rng.uniform(0.3, 1.5))
            rec.send_signal(signal.SIGINT if i % 2 else signal.SIGTERM)
            code = rec.wait(15)
            log = rec.read_log()
            # A clean stop whenever it came, start-up included (a crash is never one).
            assert code == 0 and "Traceback" not in log, (i, code, log)
            if i == FIRST_STARTUP_STOP:
                assert not bag.exists(), "the start-up stop came after the bag was opened"
            if not bag.exists():
                continue  # stopped before the bag was opened: no bag, nothing lost
            assert (bag / "metadata.yaml").exists()
            counts = bag_counts(bag)
            recorded += bool(counts.get(graph.JOINT_STATES))
            for topic in (graph.JOINT_STATES, graph.CLOCK):
                if counts.get(topic):
                    assert_gap_free(steps_of(bag, topic))
        traffic.send_signal(signal.SIGINT)
    # Enough stops found a bag with messages (not only start-ups or a recorder that had not
    # matched the traffic yet) for the gap-free checks to mean something.
    print(f"{recorded} of {STOPS_AT_RANDOM_MOMENTS} stops hit a recording bag")
    assert recorded >= STOPS_AT_RANDOM_MOMENTS // 4, recorded


@pytest.mark.nodes
def test_node_sigkill_loses_at_most_the_flush_interval(tmp_path, bag_domain, dds_env):
    bag = tmp_path / "killed"
    with ProcessSet(bag_domain, tmp_path / "logs", extra_env=dds_env) as procs:
        rec = procs.start("recorder", recorder_argv(bag, "flush_interval:=0.2"))
        traffic = procs.start("traffic", traffic_argv("--duration", "6"))
        wait_for(lambda: (bag / "killed.mcap").exists()
                 and (bag / "killed.mcap").stat().st_size > 200_000, 30)
        time.sleep(0.5)
        rec.send_signal(signal.SIGKILL)
        killed_at = time.time_ns()
        rec.wait(5)
        traffic.send_signal(signal.SIGINT)
    assert not (bag / "metadata.yaml").exists()
    recover_bag(bag)
    steps = steps_of(bag)
    assert_gap_free(steps)
    with open_bag(bag) as b:
        last = b.read_raw([graph.JOINT_STATES])[graph.JOINT_STATES].timestamps[-1]
    lost_s = (killed_at - last) / 1e9
    assert lost_s < 0.2 + 0.5, f"lost {lost_s:.3f} s of traffic"
    os.sync()
