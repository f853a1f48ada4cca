"""The bridge and the simulated drives in one process, stepped cycle by cycle (ROS-free).

:class:`CanLoop` is the CAN chain without the wall clock: it opens two python-can buses on
one in-process ``virtual`` channel (or any other interface), plays the three drives
(:class:`delta_can.virtual_drives.VirtualDriveSet`) on one and runs the bridge
(:class:`delta_can.bridge.DriveBridge`) on the other. :meth:`CanLoop.step` is one SYNC
cycle at the nominal time ``k * sync_period`` (delta_common.timebase): RPDOs + SYNC go
out, the drives answer, and the call returns the joint feedback of that SYNC. The tests
and the headless CAN benchmark use it; the realtime path is
:meth:`delta_can.bridge.DriveBridge.start_realtime`.
"""

from __future__ import annotations

import uuid
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from delta_can.bridge import BridgeState, DriveBridge, JointFeedback
from delta_can.config import BridgeConfig
from delta_can.units import DriveUnits
from delta_can.virtual_drives import VirtualDriveSet
from delta_common.robot_config import RobotConfig, as_robot_config
from delta_common.timebase import step_stamp_ns

#: What the stepped chain changes from config/can_bridge.yaml (today's stepped behaviour):
#: no soft start (the caller steps from the first sample), no heartbeat consumer on the
#: drives (they watch the wall clock, which a stepped test does not follow), SDO answers
#: allowed to take long (a test process on a loaded machine).
STEPPED_OVERRIDES = {"soft_start": False, "consumer_heartbeat_time": 0.0,
                     "bus_options": [""], "sdo_timeout": 2.0}

#: How long :meth:`CanLoop.step` waits for the TPDOs of one SYNC.
DEFAULT_FEEDBACK_TIMEOUT_S = 5.0


class CanLoopError(RuntimeError):
    """The CAN chain did not come up (drives not enabled within the given cycles)."""


class CanLoop:
    """Bridge + simulated drives on one bus, stepped by the caller (module docstring)."""

    def __init__(self, robot: RobotConfig | Mapping[str, Any] | None = None, *,
                 channel: str | None = None,
                 interface: str = "virtual", q0: ArrayLike | None = None,
                 plant: Any = None, units: DriveUnits | None = None,
                 drive_units: DriveUnits | None = None,
                 feedback_timeout_s: float = DEFAULT_FEEDBACK_TIMEOUT_S,
                 bus: Any = None, **config: Any) -> None:
        """``config``: bridge parameters over config/can_bridge.yaml and
        :data:`STEPPED_OVERRIDES`; ``units``: the bridge's (default: from robot.yaml and the
        drives' 0x6076); ``drive_units``: the simulated drives' (their direction, offset);
        ``bus``: a python-can bus for the bridge (e.g. a recording one) on ``channel``."""
        self.robot = as_robot_config(robot)
        self.channel = channel or f"delta_can_{uuid.uuid4().hex[:10]}"
        self.config = BridgeConfig.load(**{**STEPPED_OVERRIDES, "interface": interface,
                                           "channel": self.channel, **config})
        self.feedback_timeout_s = float(feedback_timeout_s)
        node_ids = self.config.node_ids
        self.drives = VirtualDriveSet(self.robot, node_ids=node_ids, plant=plant, q0=q0,
                                      units=drive_units,
                                      period_s=self.config.sync_period_ns / 1e9,
                                      ideal_latency=True)
        self.bridge = DriveBridge(self.config, self.robot, units=units, bus=bus)
        self.units = self.bridge.units
        self.k = 0
        try:
            self.drives.connect(interface, self.channel)
            self.drives.boot()
            self.bridge.connect()
            self.bridge.configure()
            self.units = self.bridge.units
        except BaseException:
            self.close()
            raise

    def step(self, command: ArrayLike | None = None, *, wait: bool = True,
             timeout_s: float | None = None) -> JointFeedback | None:
        """Set ``command`` (joint N*m, if given), run one SYNC cycle, return its feedback."""
        if command is not None:
            self.bridge.set_command(command)
        self.k += 1
        now = step_stamp_ns(self.k, self.config.sync_period_ns)
        self.bridge.step(now_ns=now)
        if not wait:
            return None
        timeout = self.feedback_timeout_s if timeout_s is None else timeout_s
        return self.bridge.wait_for_feedback(self.bridge.cycle, timeout)

    def run_until_running(self, max_cycles: int = 50) -> JointFeedback:
        """Step until the bridge is RUNNING (drives in OPERATION ENABLED)."""
        feedback = None
        for _ in range(max_cycles):
            feedback = self.step()
            if self.bridge.state is BridgeState.RUNNING and feedback is not None:
                return feedback
        raise CanLoopError(
            f"bridge not running after {max_cycles} cycles: {self.bridge.state.value}, "
            f"drives {self.drives.states()}, trip {self.bridge.trip}"
        )

    @property
    def q0(self) -> np.ndarray:
        return self.drives.q0

    def close(self) -> None:
        self.bridge.close()
        self.drives.close()

    def __enter__(self) -> CanLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
