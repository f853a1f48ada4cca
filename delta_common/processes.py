"""Start and stop ROS 2 nodes as separate processes, each in its own process group.

ROS-free (no rclpy import): the experiment runner, the benchmarks and the integration tests
use it to run every node as its own OS process, isolated in one ROS domain:

* :func:`start_process` launches ``argv`` with ``start_new_session=True`` (own session and
  process group), ``ROS_DOMAIN_ID`` set, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (no
  traffic leaves the machine), unbuffered Python output, stdout and stderr captured to one
  log file per process.
* :meth:`NodeProcess.stop` ends it: SIGINT (what Ctrl-C sends, the clean path of
  :mod:`delta_common.stop`), wait, SIGTERM, wait, then SIGKILL of the whole group. A process
  blocked inside rclpy's C++ code may not react to the first two; the group kill always works
  and also takes any children with it.
* :class:`ProcessSet` is the context manager of a run: every process it started is stopped,
  in reverse start order, however the block ends.
* :func:`lease_domain_id` picks a ROS domain ID nobody on this machine uses (no live DDS
  participant on its ports, and no other lease held: ``domain_coordinator``, the ROS 2
  test tool, binds a port per domain ID) and holds it.

Typical use (a test or the experiment runner)::

    with lease_domain_id(range(40, 50)) as domain, ProcessSet(domain, log_dir) as procs:
        procs.start("controller", [sys.executable, "-m", "delta_control.node"])
        procs.start("simulator", ["delta_simulator", "--ros-args", "-p", "mode:=lockstep"])
        procs["simulator"].wait(timeout=60.0)
    # every process stopped here; logs in log_dir/<name>.log
"""

from __future__ import annotations

import contextlib
import errno
import os
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from domain_coordinator import domain_id as coordinated_domain_id

#: Grace periods of :meth:`NodeProcess.stop`, seconds.
DEFAULT_SIGINT_GRACE_S = 5.0
DEFAULT_SIGTERM_GRACE_S = 2.0
#: RTPS well-known ports (DDSI-RTPS 2.x, section 9.6.1.1): PB + DG * domain + offsets.
RTPS_PORT_BASE = 7400
RTPS_DOMAIN_GAIN = 250
RTPS_UNICAST_METATRAFFIC_OFFSET = 10
RTPS_PARTICIPANT_GAIN = 2
#: Highest domain ID whose RTPS ports fit below 65536 (ROS 2 documents 0..232 on Linux).
MAX_DOMAIN_ID = 232


class ProcessError(RuntimeError):
    """A node process could not be started, or a domain ID could not be leased."""


@dataclass(frozen=True)
class StopResult:
    """How a process ended: its return code and the last signal :meth:`stop` had to send."""

    returncode: int | None
    signal_used: str  # "none" (already exited), "SIGINT", "SIGTERM" or "SIGKILL"

    @property
    def clean(self) -> bool:
        """True when the process exited on its own or on SIGINT with return code 0."""
        return self.signal_used in ("none", "SIGINT") and self.returncode == 0


def ros_environment(
    domain_id: int, extra_env: Mapping[str, str] | None = None
) -> dict[str, str]:
    """The environment of a node process: this one's, isolated in ``domain_id``."""
    _check_domain_id(domain_id)
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy, conflicts with the above
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("RCUTILS_COLORIZED_OUTPUT", "0")
    if extra_env:
        env.update(extra_env)
    return env


#: Entry points (``python -m <module>``) whose first act is to install the stop state
#: (:mod:`delta_common.stop`): a process of one of them starts with SIGINT and SIGTERM
#: blocked, so that a stop signal even while the interpreter itself starts stays pending
#: until the node's handler takes it, and the node ends cleanly (exit 0) whenever it came.
STOP_STATE_ENTRY_MODULES = frozenset({"delta_common.node_main", "delta_bag.recorder_node",
                                      "delta_bag.replay"})


@contextlib.contextmanager
def _stop_signals_blocked(blocked: bool) -> Iterator[None]:
    """SIGINT and SIGTERM blocked in this thread for the block (a child forked meanwhile
    inherits the mask; signals to this process stay pending until the block ends)."""
    if not blocked:
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


class NodeProcess:
    """One node process in its own process group, its output going to ``log_path``."""

    def __init__(
        self,
        name: str,
        argv: Sequence[str],
        *,
        domain_id: int,
        log_path: str | os.PathLike[str] | None = None,
        extra_env: Mapping[str, str] | None = None,
        cwd: str | os.PathLike[str] | None = None,
    ) -> None:
        if not argv:
            raise ProcessError(f"process '{name}': empty command line")
        self.name = name
        self.argv = [str(a) for a in argv]
        #: ``python -m delta_...``: one of our nodes, which dumps its stacks on SIGUSR1.
        self._dump_stacks_on_stall = len(self.argv) > 2 and self.argv[1] == "-m" and \
            self.argv[2].startswith("delta_")
        #: An entry point that installs the stop state first: started with SIGINT and
        #: SIGTERM blocked, which the stop state unblocks once it catches them.
        self._defer_stop_signals = self._dump_stacks_on_stall and \
            self.argv[2] in STOP_STATE_ENTRY_MODULES
        self.domain_id = domain_id
        self.log_path = Path(log_path) if log_path is not None else None
        self._env = ros_environment(domain_id, extra_env)
        self._cwd = cwd
        self._popen: subprocess.Popen[bytes] | None = None
        self._log_file: IO[bytes] | None = None
        self._sigint_sent_at: float | None = None
        self.stop_result: StopResult | None = None

    # -- life cycle -------------------------------------------------------------------------
    def start(self) -> NodeProcess:
        """Launch the process (own session and group); :class:`ProcessError` if it cannot."""
        if self._popen is not None:
            raise ProcessError(f"process '{self.name}' already started")
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log_file = self.log_path.open("wb")
            out: int | IO[bytes] = self._log_file
        else:
            out = subprocess.DEVNULL
        try:
            with _stop_signals_blocked(self._defer_stop_signals):
                self._popen = subprocess.Popen(
                    self.argv,
                    env=self._env,
                    cwd=self._cwd,
                    stdin=subprocess.DEVNULL,
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                )
        except OSError as exc:
            self._close_log()
            raise ProcessError(f"cannot start '{self.name}' ({self.argv[0]}): {exc}") from None
        return self

    @property
    def pid(self) -> int:
        """Process ID (also its process-group ID)."""
        if self._popen is None:
            raise ProcessError(f"process '{self.name}' not started")
        return self._popen.pid

    @property
    def returncode(self) -> int | None:
        """Return code once it has exited (negative: killed by that signal), else None."""
        return None if self._popen is None else self._popen.poll()

    def running(self) -> bool:
        """True while the process has not exited."""
        return self._popen is not None and self._popen.poll() is None

    def wait(self, timeout: float | None = None) -> int | None:
        """Wait for the process to exit; its return code, or None on timeout."""
        if self._popen is None:
            raise ProcessError(f"process '{self.name}' not started")
        try:
            return self._popen.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def send_signal(self, signum: int) -> None:
        """Send ``signum`` to the whole process group (no error if it is gone)."""
        if self._popen is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self._popen.pid, signum)

    def request_stop(self) -> None:
        """Send the SIGINT of :meth:`stop` now, without waiting (:meth:`stop` then only
        waits for it): several processes can end at the same time. No-op once stopping."""
        if self._popen is not None and self.stop_result is None and \
                self._sigint_sent_at is None and self._popen.poll() is None:
            self.send_signal(signal.SIGINT)
            self._sigint_sent_at = time.monotonic()

    def stop(
        self,
        sigint_grace_s: float = DEFAULT_SIGINT_GRACE_S,
        sigterm_grace_s: float = DEFAULT_SIGTERM_GRACE_S,
    ) -> StopResult:
        """End the process: SIGINT, wait, SIGTERM, wait, SIGKILL of its group.

        Idempotent: a second call returns the first result. Whatever happens, the group is
        swept with SIGKILL at the end so that no child of the node outlives it. After
        :meth:`request_stop` the SIGINT is not sent again (a second one kills our nodes at
        once, :mod:`delta_common.stop`); its grace counts from when it was sent.
        """
        if self.stop_result is not None:
            return self.stop_result
        if self._popen is None:
            self.stop_result = StopResult(None, "none")
            return self.stop_result
        used = "none"
        try:
            if self._popen.poll() is None or self._sigint_sent_at is not None:
                for signum, grace, label in (
                    (signal.SIGINT, sigint_grace_s, "SIGINT"),
                    (signal.SIGTERM, sigterm_grace_s, "SIGTERM"),
                ):
                    if signum == signal.SIGINT and self._sigint_sent_at is not None:
                        used = label
                        left = grace - (time.monotonic() - self._sigint_sent_at)
                        if self.wait(max(left, 0.0)) is not None:
                            break
                        continue
                    if signum == signal.SIGTERM and self._dump_stacks_on_stall:
                        # Our nodes dump every thread's Python stack to their log on
                        # SIGUSR1 (delta_common.stop): where the process hung, for the log.
                        self._popen.send_signal(signal.SIGUSR1)
                        self.wait(0.5)
                    self.send_signal(signum)
                    used = label
                    if self.wait(grace) is not None:
                        break
                else:
                    self.send_signal(signal.SIGKILL)
                    used = "SIGKILL"
                    self._popen.wait()
        finally:
            # Leftover children in the group (the leader may have exited without them).
            self.send_signal(signal.SIGKILL)
            if self._popen.poll() is None:  # pragma: no cover - only on an exception above
                self._popen.kill()
                self._popen.wait()
            self._close_log()
        self.stop_result = StopResult(self._popen.returncode, used)
        return self.stop_result

    def read_log(self) -> str:
        """Everything the process wrote so far (empty without a log file)."""
        if self.log_path is None or not self.log_path.exists():
            return ""
        if self._log_file is not None:
            self._log_file.flush()
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def _close_log(self) -> None:
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None

    def __enter__(self) -> NodeProcess:
        if self._popen is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def __repr__(self) -> str:
        state = "not started" if self._popen is None else f"pid {self._popen.pid}"
        return f"NodeProcess({self.name!r}, {state}, domain {self.domain_id})"


def start_process(name: str, argv: Sequence[str], *,
                  log_dir: str | os.PathLike[str] | None = None, **kwargs: Any) -> NodeProcess:
    """Start ``argv`` as node process ``name``; output to ``log_dir/<name>.log`` if given;
    ``kwargs`` (``domain_id``, ``extra_env``, ``cwd``) as for :class:`NodeProcess`."""
    log_path = Path(log_dir) / f"{name}.log" if log_dir is not None else None
    return NodeProcess(name, argv, log_path=log_path, **kwargs).start()


class ProcessSet:
    """Node processes of one run; all stopped (reverse start order) when the block ends."""

    def __init__(
        self,
        domain_id: int,
        log_dir: str | os.PathLike[str] | None = None,
        *,
        extra_env: Mapping[str, str] | None = None,
        sigint_grace_s: float = DEFAULT_SIGINT_GRACE_S,
        sigterm_grace_s: float = DEFAULT_SIGTERM_GRACE_S,
    ) -> None:
        _check_domain_id(domain_id)
        self.domain_id = domain_id
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self._extra_env = dict(extra_env or {})
        self._grace = (sigint_grace_s, sigterm_grace_s)
        self._procs: dict[str, NodeProcess] = {}

    def start(
        self,
        name: str,
        argv: Sequence[str],
        *,
        extra_env: Mapping[str, str] | None = None,
        cwd: str | os.PathLike[str] | None = None,
    ) -> NodeProcess:
        """Start one more process; names must be unique within the set."""
        if name in self._procs:
            raise ProcessError(f"a process named '{name}' is already in this set")
        env = {**self._extra_env, **(extra_env or {})}
        proc = start_process(
            name, argv, domain_id=self.domain_id, log_dir=self.log_dir, extra_env=env, cwd=cwd
        )
        self._procs[name] = proc
        return proc

    def __getitem__(self, name: str) -> NodeProcess:
        return self._procs[name]

    def __iter__(self) -> Iterator[NodeProcess]:
        return iter(list(self._procs.values()))

    def exited(self) -> list[NodeProcess]:
        """The processes that have already exited (a run checks this for crashed nodes)."""
        return [p for p in self._procs.values() if not p.running()]

    def stop_all(self, *, together: bool = False) -> dict[str, StopResult]:
        """Stop every process, last started first; their :class:`StopResult` by name.

        ``together``: SIGINT to all of them first, then wait for each (they shut down at
        the same time instead of one after the other; escalation as in
        :meth:`NodeProcess.stop`, each on its own grace).
        """
        names = list(reversed(list(self._procs)))
        if together:
            for name in names:
                self._procs[name].request_stop()
        results: dict[str, StopResult] = {}
        for name in names:
            results[name] = self._procs[name].stop(*self._grace)
        return results

    def __enter__(self) -> ProcessSet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


# -- domain IDs ----------------------------------------------------------------------------
def _check_domain_id(domain_id: int) -> None:
    if not isinstance(domain_id, int) or not 0 <= domain_id <= MAX_DOMAIN_ID:
        raise ProcessError(f"ROS domain ID must be an integer in 0..{MAX_DOMAIN_ID}: {domain_id}")


def rtps_unicast_port(domain_id: int, participant_id: int) -> int:
    """UDP port of participant ``participant_id``'s unicast metatraffic in ``domain_id``."""
    return (
        RTPS_PORT_BASE
        + RTPS_DOMAIN_GAIN * domain_id
        + RTPS_UNICAST_METATRAFFIC_OFFSET
        + RTPS_PARTICIPANT_GAIN * participant_id
    )


def domain_has_participants(domain_id: int, participants_checked: int = 4) -> bool:
    """True if a DDS participant of this machine seems to live in ``domain_id``.

    Fast DDS gives the first participant of a domain ID 0 and binds its unicast
    metatraffic port exclusively; a port we cannot bind means a participant exists.
    """
    _check_domain_id(domain_id)
    for participant in range(participants_checked):
        port = rtps_unicast_port(domain_id, participant)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            try:
                sock.bind(("0.0.0.0", port))
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    return True
                raise
    return False


class _NoFreeDomain(Exception):  # noqa: N818 - internal signal of the selector
    """Every candidate has a live participant."""


class DomainLease:
    """A ROS domain ID held until :meth:`release` (``domain_coordinator`` keeps a port bound)."""

    def __init__(self, domain_id: int, held: contextlib.AbstractContextManager[int]) -> None:
        self.domain_id = domain_id
        self._held: contextlib.AbstractContextManager[int] | None = held

    def release(self) -> None:
        """Give the domain ID back."""
        if self._held is not None:
            # Always left without the exception: domain_coordinator's context manager
            # catches an OSError (a TimeoutError too) raised in its body and then fails with
            # "generator didn't stop after throw()", hiding the real error (docs/reliability.md).
            held, self._held = self._held, None
            held.__exit__(None, None, None)

    def __enter__(self) -> int:
        return self.domain_id

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __int__(self) -> int:
        return self.domain_id


def _selector(ids: Sequence[int]) -> Callable[[], int]:
    """``domain_coordinator``'s selector over ``ids``, in order and round again, skipping
    the domains in which a DDS participant lives (a node started without a lease)."""
    state = {"next": 0}

    def select() -> int:
        for _ in range(len(ids)):
            domain_id = ids[state["next"] % len(ids)]
            state["next"] += 1
            if not domain_has_participants(domain_id):
                return domain_id
        raise _NoFreeDomain()

    return select


def lease_domain_id(
    candidates: Iterable[int] = range(40, 50), *, attempts: int = 3, retry_s: float = 0.5
) -> DomainLease:
    """Lease the first free domain ID of ``candidates``; :class:`ProcessError` if none.

    Free means: no other lease held (``domain_coordinator`` binds the port
    ``32768 + domain ID`` for as long as the lease lasts; the kernel releases it when the
    holder dies) and no live DDS participant on its ports.
    """
    ids = list(candidates)
    for domain_id in ids:
        _check_domain_id(domain_id)
    for _ in range(attempts):
        if ids:
            held = coordinated_domain_id(_selector(ids))
            try:
                return DomainLease(held.__enter__(), held)
            except (_NoFreeDomain, RuntimeError):  # all busy, or all bound by other leases
                pass
        time.sleep(retry_s)
    raise ProcessError(f"no free ROS domain ID among {ids[0]}..{ids[-1]}" if ids else "no IDs")


def free_domain_id(candidates: Iterable[int] = range(40, 50)) -> int:
    """A domain ID with no live participant right now (no lease kept: racy, prefer
    :func:`lease_domain_id`)."""
    with lease_domain_id(candidates, attempts=1) as domain_id:
        return domain_id
