"""Real autopilot SITLs as child processes, placed at a mission's start positions.

* ``common``: what every autopilot launcher shares: the mission's start positions as geodetic
  homes (the same ``LocalTangentPlane`` ``fly`` builds its frame with), ``--home`` parsing,
  and a group of child processes, each in its own working directory with its output in a log
  file, stopped by PID (SIGTERM, then SIGKILL after a grace period).
* ``ardupilot``: ArduCopter SITL (``gcs-formation arducopter-sitl``, class ``ArduCopterSitl``).
* ``px4``: PX4 SITL with SIH (``gcs-formation px4-sitl``, class ``Px4Sitl``), fresh parameters
  each run, in run directories of our own.
"""

from gcs_formation.autopilots.ardupilot import ArduCopterSitl
from gcs_formation.autopilots.common import SitlExitedEarly
from gcs_formation.autopilots.px4 import Px4Sitl

__all__ = ["ArduCopterSitl", "Px4Sitl", "SitlExitedEarly"]
