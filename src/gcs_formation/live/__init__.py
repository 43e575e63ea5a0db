"""The live view: a read-only page in the browser that shows a flight as it goes (issue 13, part 2).

`LiveView` serves the page (aiohttp: HTTP, WebSocket and the static files in ``static/``, all from
the package, nothing from the network) and pushes the latest frame to every browser over a
WebSocket, at most ``max_rate_hz`` times a wall second per browser whatever the speed-up.
The station calls ``publish(frame)`` from its control tick: it never awaits and only keeps a
reference to the frame (a few hundred nanoseconds, ``benchmarks/bench_live.py``); encoding and
sending happen in one sender task per browser, latest frame only, so a slow or stuck browser
never slows the station or the other browsers. Design and measurements: ``docs/notes-live.md``.

Use::

    view = LiveView("127.0.0.1", 8765, plan=plan_summary(mission_plan))
    host, port = await view.start()      # prints one warning line to stderr off loopback
    print(view.url)
    ...
    view.publish(frame)                  # every tick (never awaits, never raises)
    ...
    await view.stop()

**The plan** (``plan=``, sent to each browser when it connects; `plan_summary` builds it from a
`MissionPlan`)::

    {"name": str, "end_s": float,
     "formations": [str, ...],           # formation names, in the plan's order
     "vehicles": [str, ...],             # vehicle names, v = 3 f + r
     "min_separation_m": float,
     "obstacles": [{"name": str, "kind": "sphere", "centre_enu_m": [x, y, z], "radius_m": float,
                    "margin_m": float}
                   | {"name": str, "kind": "cylinder", "x_m": float, "y_m": float,
                      "radius_m": float, "z_min_m": float | None, "z_max_m": float | None,
                      "margin_m": float}, ...]}   # None: open at that end

**A frame** (what ``publish`` takes; world ENU metres, radians, mission seconds)::

    {"t": float,                         # mission time, s
     "stage": str,                       # the station's stage, e.g. "mission", "landing"
     "phase": str | None,                # the mission phase's name, None outside the mission
     "formations": [                     # one per formation, in the plan's order
        {"name": str,
         "positions_enu": [[x, y, z]] * 3,   # the vehicles R1..R3, measured, m
         "reference_enu": [[x, y, z]] * 3,   # where the reference puts them, m
         "error": [9 floats],                # q_d - q in SPEC order [xf, yf, zf, d1, d2, beta,
                                             #   phi, theta, psi] (m and rad, angles wrapped)
         "norms": [shape, orientation_rad, centroid_m]},  # the three error norms
        ...],
     "links": [{"name": str, "silence_s": float, "state": "ok" | "LOST"}, ...],
     "separation": {"min_m": float,          # the closest two vehicles, m
                    "pair": [str, str],      # their names
                    "clearance_m": float | None,  # the closest approach to an obstacle's
                    "obstacle": str | None}       #   surface, m, and its name
                   | None}

Lists may be numpy arrays and numbers numpy scalars (converted when the frame is encoded, in the
sender, not in ``publish``); non-finite numbers reach the page as ``null``. The view keeps a
reference to the frame until the next one: build a new dict each tick, do not mutate a published
one. Keys beyond these are passed through to the page untouched.
"""

from gcs_formation.live.plan import plan_summary
from gcs_formation.live.server import LiveView, is_loopback_address, network_warning

__all__ = ["LiveView", "is_loopback_address", "network_warning", "plan_summary"]
