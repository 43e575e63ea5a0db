"""Real autopilot SITLs as child processes, placed at a mission's start positions.

* ``common``: what every autopilot launcher shares: the mission's start positions as geodetic
  homes (the same ``LocalTangentPlane`` ``fly`` builds its frame with), ``--home`` parsing,
  and a group of child processes, each in its own working directory with its output in a log
  file, stopped by PID (SIGTERM, then SIGKILL after a grace period).
* ``ardupilot``: ArduCopter SITL (``gcs-formation arducopter-sitl``, class ``ArduCopterSitl``).

A PX4 launcher goes beside them as ``px4.py`` (AUTOPILOTS.md has its command line and ports).
"""

from gcs_formation.autopilots.ardupilot import ArduCopterSitl
from gcs_formation.autopilots.common import SitlExitedEarly

__all__ = ["ArduCopterSitl", "SitlExitedEarly"]
