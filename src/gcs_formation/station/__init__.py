"""The flight: preflight, arm, take-off, fixed-rate ticks, landing.

Also its safety rules, mission clock, status line and the bundled-SITL demo.
"""
