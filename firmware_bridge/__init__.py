"""The one place that knows MAVLink and PX4: links, typed messages, frame conversions.

It imports nothing from ``companion`` or ``sim``: both depend on it (pyproject.toml's
import-linter contract).

- :mod:`firmware_bridge.contract`: ids, endpoints, message set, stream rates and PX4 modes
  that both ends of the link read (docs/mavlink-contract.md).
- :mod:`firmware_bridge.samples`: the typed IMU / attitude / position samples, paper frames.
- :mod:`firmware_bridge.frames`: NED/FRD <-> the paper's frames (a 180 deg turn about x).
- :mod:`firmware_bridge.telemetry`: HIGHRES_IMU / ATTITUDE_QUATERNION / LOCAL_POSITION_NED
  <-> :mod:`firmware_bridge.samples`, with field-by-field validation.
- :mod:`firmware_bridge.motors`: thrust (N) <-> normalised motor command, and
  SET_ACTUATOR_CONTROL_TARGET.
- :mod:`firmware_bridge.link`: a MAVLink 2 link chosen by its URL, heartbeats, stream
  requests, peer (armed / offboard) state, .tlog recording.
- :mod:`firmware_bridge.transport`: the link chosen by its URL, MAVLink or (``dds:``) PX4's
  uXRCE-DDS topics; both deliver and take the contract's messages.
- :mod:`firmware_bridge.dds`: PX4 v1.14+ over DDS: IDL types per release, topic names, links.
- :mod:`firmware_bridge.logs`: .tlog and PX4 .ulg readers for replay.
- ``firmware_bridge/px4/``: mixer, parameter and stream files for a real PX4 (docs/px4.md).
"""
