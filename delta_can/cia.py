"""CiA 301 / CiA 402 constants and small helpers shared by the bridge and the drives.

Object dictionary indices, COB-IDs, the PDO layouts the bridge maps, the bus-load
estimate, one-``struct`` PDO packing, CiA 402 state names from statuswords, EMCY / 0x603F
error code texts and SocketCAN error-frame classes. ROS-free, NumPy-free.
"""

from __future__ import annotations

import struct

import canopen
from canopen.profiles.p402 import State402

# -- object dictionary (CiA 301 / CiA 402) ----------------------------------------------------
OD_ERROR_REGISTER = 0x1001
OD_SYNC_COB_ID = 0x1005
OD_CYCLE_PERIOD = 0x1006
OD_CONSUMER_HEARTBEAT = 0x1016
OD_PRODUCER_HEARTBEAT = 0x1017
OD_IDENTITY = 0x1018
OD_ABORT_CONNECTION = 0x6007
OD_ERROR_CODE = 0x603F
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_QUICK_STOP_OPTION = 0x605A
OD_MODE = 0x6060
OD_MODE_DISPLAY = 0x6061
OD_POSITION_ACTUAL = 0x6064
OD_VELOCITY_ACTUAL = 0x606C
OD_TARGET_TORQUE = 0x6071
OD_MAX_TORQUE = 0x6072
OD_TORQUE_DEMAND = 0x6074
OD_RATED_TORQUE = 0x6076
OD_TORQUE_ACTUAL = 0x6077
OD_ENCODER_RESOLUTION = 0x608F
OD_GEAR_RATIO = 0x6091
OD_SUPPORTED_MODES = 0x6502

# -- COB-IDs and NMT ----------------------------------------------------------------------
NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
HEARTBEAT_COB_BASE = 0x700
#: 0x1005 bit 30: this node generates SYNC (CiA 301).
SYNC_GENERATE_BIT = 0x4000_0000
NMT_STATE_OPERATIONAL = 0x05
NMT_STATE_BOOTUP = 0x00

# -- EMCY / error codes (CiA 301 table 21, CiA 402 annex) ---------------------------------
EMCY_GENERIC = 0x1000
EMCY_OVERCURRENT = 0x2310
EMCY_CAN_PASSIVE = 0x8120
EMCY_HEARTBEAT = 0x8130  # life guard error or heartbeat error
EMCY_BUS_OFF_RECOVERED = 0x8140
EMCY_SPEED = 0x8400
#: 0x1001 error register bits.
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_COMMUNICATION = 0x10

_ERROR_TEXTS = {
    0x0000: "no error",
    EMCY_GENERIC: "generic error",
    EMCY_OVERCURRENT: "continuous over current (device output side)",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4310: "drive temperature",
    EMCY_CAN_PASSIVE: "CAN in error passive mode",
    EMCY_HEARTBEAT: "life guard error or heartbeat error",
    EMCY_BUS_OFF_RECOVERED: "recovered from bus off",
    EMCY_SPEED: "velocity speed controller (speed limit)",
    0x8611: "following error",
    0x7305: "incremental sensor 1 fault",
}


def error_code_text(code: int) -> str:
    """A CiA 301/402 error code (EMCY, 0x603F) as text: the code's own name, else its class."""
    if code in _ERROR_TEXTS:
        return _ERROR_TEXTS[code]
    return canopen.emcy.EmcyError(code, 0, b"", 0.0).get_desc().lower() or "unknown"


# -- CiA 402 states -----------------------------------------------------------------------
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
FAULT = "FAULT"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
#: States in which a drive applies no torque after a quick stop (what a stop confirms).
STOPPED_STATES = (QUICK_STOP_ACTIVE, SWITCH_ON_DISABLED)
STATUSWORD_FAULT_BIT = 0x0008
CW_FAULT_RESET = 0x0080
CW_DISABLE_VOLTAGE = 0x0000


def cia402_state(statusword: int) -> str:
    """The CiA 402 state name of a statusword (canopen's ``State402.SW_MASK``)."""
    for state, (mask, value) in State402.SW_MASK.items():
        if statusword & mask == value:
            return state
    return "UNKNOWN"


def controlword_towards_enabled(state: str, last_controlword: int) -> int:
    """The next controlword on the way to OPERATION ENABLED from ``state`` (non-blocking).

    Uses canopen's ``State402.TRANSITIONTABLE`` / ``next_state_indirect``; in FAULT it
    alternates 0x0000 / 0x0080 so that the drive sees the rising edge of fault reset.
    """
    if state == OPERATION_ENABLED:
        return State402.CW_OPERATION_ENABLED
    if state == FAULT:
        return 0x0000 if last_controlword & CW_FAULT_RESET else CW_FAULT_RESET
    if (state, OPERATION_ENABLED) in State402.TRANSITIONTABLE:
        return State402.TRANSITIONTABLE[(state, OPERATION_ENABLED)]
    following = State402.next_state_indirect(state)
    if following and (state, following) in State402.TRANSITIONTABLE:
        return State402.TRANSITIONTABLE[(state, following)]
    return State402.CW_DISABLE_VOLTAGE  # NOT READY / FAULT REACTION / UNKNOWN: wait


# -- PDO layouts and bus load ------------------------------------------------------------
PdoLayout = tuple[tuple[int, int, tuple[tuple[int, int], ...]], ...]
#: The PDO mapping the bridge writes: (PDO number, COB-ID base, [(index, bits)]).
RPDO_LAYOUT: PdoLayout = (
    (1, 0x200, ((OD_CONTROLWORD, 16), (OD_TARGET_TORQUE, 16))),
)
TPDO_LAYOUTS: dict[str, PdoLayout] = {
    "full": (
        (1, 0x180, ((OD_STATUSWORD, 16), (OD_POSITION_ACTUAL, 32), (OD_MODE_DISPLAY, 8))),
        (2, 0x280, ((OD_VELOCITY_ACTUAL, 32), (OD_TORQUE_ACTUAL, 16))),
    ),
    "compact": (
        (1, 0x180, ((OD_STATUSWORD, 16), (OD_POSITION_ACTUAL, 32), (OD_TORQUE_ACTUAL, 16))),
    ),
}
#: Transmission type 1: synchronous, every SYNC (CiA 301).
SYNC_EVERY_CYCLE = 1


def frame_bits(data_bytes: int) -> int:
    """Bits on the wire of a CAN 2.0A data frame, worst-case bit stuffing, with the IFS."""
    stuffed = 34 + 8 * data_bytes  # SOF .. CRC, where stuffing applies
    return 47 + 8 * data_bytes + (stuffed - 1) // 4


def bus_load(layout: PdoLayout, drives: int = 3, period_s: float = 1e-3,
             bitrate: int = 1_000_000, heartbeat_period_s: float = 0.0) -> float:
    """Fraction of the bus one cycle takes: SYNC + RPDO1 + the TPDOs of every drive.

    ``heartbeat_period_s`` > 0 adds the bridge's heartbeat (one 1-byte frame per period).
    """
    per_drive = sum(frame_bits(sum(b for _, b in e) // 8) for _, _, e in RPDO_LAYOUT)
    per_drive += sum(frame_bits(sum(b for _, b in e) // 8) for _, _, e in layout)
    bits = frame_bits(0) + drives * per_drive
    if heartbeat_period_s > 0:
        bits += frame_bits(1) * period_s / heartbeat_period_s
    return bits / (period_s * bitrate)


_STRUCT_CODES = {
    (8, True): "b", (8, False): "B", (16, True): "h", (16, False): "H",
    (32, True): "i", (32, False): "I",
}


def pdo_struct(pdo_map: canopen.pdo.PdoMap) -> tuple[tuple[int, ...], struct.Struct] | None:
    """(mapped indices, little-endian ``struct``) of a PDO of whole 8/16/32-bit integers.

    The cyclic path packs and unpacks PDOs in one ``struct`` call (canopen's per-variable
    ``raw`` costs several microseconds each); None when the mapping has anything else.
    """
    codes = []
    indices = []
    for var in pdo_map:
        if not var.length:
            continue
        signed = var.od.data_type in canopen.objectdictionary.SIGNED_TYPES
        code = _STRUCT_CODES.get((var.length, signed))
        if code is None or var.offset % 8:
            return None
        codes.append(code)
        indices.append(var.index)
    return tuple(indices), struct.Struct("<" + "".join(codes))


# -- error frames (SocketCAN <linux/can/error.h>; python-can puts the class in the ID) -------
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
#: data[1] of a CAN_ERR_CRTL frame.
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

_ERROR_CLASSES = (
    (CAN_ERR_TX_TIMEOUT, "TX timeout"), (CAN_ERR_LOSTARB, "lost arbitration"),
    (CAN_ERR_CRTL, "controller"), (CAN_ERR_PROT, "protocol violation"),
    (CAN_ERR_TRX, "transceiver"), (CAN_ERR_ACK, "no ACK"), (CAN_ERR_BUSOFF, "bus off"),
    (CAN_ERR_BUSERROR, "bus error"), (CAN_ERR_RESTARTED, "controller restarted"),
)


def error_frame_classes(arbitration_id: int) -> list[str]:
    """The error classes of a SocketCAN error frame's ID, as text."""
    return [name for bit, name in _ERROR_CLASSES if arbitration_id & bit]


def error_frame_passive(arbitration_id: int, data: bytes | bytearray) -> bool:
    """A controller-problem error frame that reports error passive (RX or TX)."""
    return bool(arbitration_id & CAN_ERR_CRTL) and len(data) > 1 and bool(
        data[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE))
