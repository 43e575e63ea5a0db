"""Bundled SITL emulator: the paper's quadrotor behind a MAVLink UDP endpoint.

Never imports gcs_formation: MAVLink is the only contract between the two.
"""
