"""CANopen CiA 402 drive bridge (python-can + canopen) and simulated drives.

ROS-free core: :mod:`delta_can.units`, :mod:`delta_can.bridge`, :mod:`delta_can.drive_model`,
:mod:`delta_can.virtual_drives`, :mod:`delta_can.loop`; ROS node:
:mod:`delta_can.bridge_node` (``delta_can_bridge``). See docs/can_bridge.md.
"""
