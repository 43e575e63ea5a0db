"""Vehicle state as data: what a remote vehicle last said, and an awaitable "latest value" cell.

Times: ``received_s`` is this process's ``time.monotonic()`` at arrival; ``time_boot_ms`` is the
vehicle's own clock (simulated time when an emulator runs sped up).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """One HEARTBEAT from the autopilot. ``flavour`` is "ardupilot", "px4" or "other"."""

    received_s: float
    autopilot: int  # MAV_AUTOPILOT: 3 ARDUPILOTMEGA, 12 PX4
    flavour: str
    vehicle_type: int  # MAV_TYPE
    base_mode: int
    custom_mode: int
    mode: str  # flavour's mode name, e.g. "GUIDED", "OFFBOARD", "AUTO.LOITER"
    armed: bool
    system_status: int  # MAV_STATE


@dataclass(frozen=True, slots=True)
class GlobalPosition:
    """GLOBAL_POSITION_INT in SI units: deg, deg, m AMSL, m above home, NED velocity m/s."""

    time_boot_ms: int
    received_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float
    velocity_ned_mps: Vec3


@dataclass(frozen=True, slots=True)
class LocalPosition:
    """LOCAL_POSITION_NED: m and m/s in the vehicle's own NED frame (origin: its EKF origin)."""

    time_boot_ms: int
    received_s: float
    position_ned_m: Vec3
    velocity_ned_mps: Vec3


@dataclass(frozen=True, slots=True)
class Home:
    """HOME_POSITION: geodetic (deg, deg, m AMSL) and the same point in the vehicle's LOCAL_NED, m."""

    received_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    position_ned_m: Vec3


@dataclass(frozen=True, slots=True)
class StatusText:
    """STATUSTEXT: MAV_SEVERITY (0 emergency .. 7 debug) and the text."""

    received_s: float
    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class Snapshot:
    """What a control tick reads without awaiting: the latest position in the common ENU frame.

    ``time_boot_s`` is the vehicle's clock when it measured that position (simulated time when
    sped up); ``received_s`` the monotonic arrival time here.
    """

    system_id: int
    position_enu_m: Vec3  # east, north, up in the common tangent plane
    velocity_enu_mps: Vec3
    time_boot_s: float
    received_s: float


class Latest(Generic[T]):
    """The latest value of one piece of vehicle state, awaitable and iterable.

    ``value`` is None until the first update. ``await cell.wait_for(pred, timeout)`` returns the
    first value (current or future) satisfying ``pred``; ``async for v in cell.updates()`` yields
    each new value (latest-only: a slow consumer skips intermediate ones, never queues them).
    Setting a value costs one attribute write when nobody waits.
    """

    __slots__ = ("_waiters", "name", "value", "version")

    def __init__(self, name: str) -> None:
        self.name = name
        self.value: T | None = None
        self.version = 0
        self._waiters: list[asyncio.Future[T]] = []

    def set(self, value: T) -> None:
        self.value = value
        self.version += 1
        if self._waiters:
            waiters, self._waiters = self._waiters, []
            for f in waiters:
                if not f.done():
                    f.set_result(value)

    async def next(self) -> T:
        """The next value set after this call."""
        f: asyncio.Future[T] = asyncio.get_running_loop().create_future()
        self._waiters.append(f)
        try:
            return await f
        finally:
            if not f.done():
                f.cancel()
                self._remove(f)

    def _remove(self, f: asyncio.Future[T]) -> None:
        with contextlib.suppress(ValueError):
            self._waiters.remove(f)

    async def wait_for(self, predicate: Callable[[T], bool] | None = None, timeout: float | None = None) -> T:
        """First value satisfying ``predicate`` (any value when None); TimeoutError after ``timeout`` s."""

        async def _wait() -> T:
            v = self.value
            while v is None or (predicate is not None and not predicate(v)):
                v = await self.next()
            return v

        return await asyncio.wait_for(_wait(), timeout)

    async def updates(self) -> AsyncIterator[T]:
        """Yield each new value as it arrives (not the current one)."""
        while True:
            yield await self.next()
