"""One remote autopilot: awaited state, acknowledged commands, ArduPilot / PX4 flavours."""
