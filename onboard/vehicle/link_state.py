"""The bottom layer of `LinkCore`: what the link knows of its vehicle, its two clocks and their deadlines, and the
frames and events it has queued for the adapter.

Vehicle time
------------
Timeouts run on the vehicle's clock, measured from the ``time_boot_ms`` of received
telemetry (ATTITUDE, LOCAL_POSITION_NED, ...), so a simulator running at 50x real time, in lockstep or
slower than real time gets the same behaviour as a real vehicle (ArduPilot SITL ``--speedup`` runs every
timer on simulated time, too). Each deadline also has a wall-clock safety net (``wall_timeout_factor`` times
longer) so that a vehicle that stops talking cannot hang a procedure. Before the first timestamped message
(ArduPilot sends only HEARTBEAT until asked) deadlines count wall time, and switch to vehicle time for the
rest of their duration once the vehicle clock is known.
"""

from __future__ import annotations

from dataclasses import dataclass

from onboard.vehicle.link_config import LinkConfig
from onboard.vehicle.link_events import LinkEvent, LinkStats
from onboard.vehicle.telemetry import Attitude, Battery, GlobalPosition, Home, LandedState, Sample, VehicleState
from skybid.flavors import Flavor, FlightMode
from skybid.mavcodec import MavCodec, MAVLinkMessage


@dataclass(slots=True)
class Deadline:
    """A deadline in vehicle time with its wall-clock safety net (``vehicle_s`` None: no vehicle clock yet)."""

    vehicle_s: float | None
    wall_s: float


class LinkState:
    """The vehicle state, clocks and output queues every layer of `LinkCore` shares (not used on its own)."""

    def __init__(self, config: LinkConfig) -> None:
        self.config = config
        first_sysid = config.own_sysid or config.vehicle_sysid or 1
        self.codec = MavCodec(first_sysid, config.own_compid, config.signing)
        self.stats = LinkStats(self.codec.stats)
        self._frames: list[bytes] = []
        self._events: list[LinkEvent] = []
        # clocks
        self._wall_s = 0.0
        self._vehicle_s: float | None = None
        self._boot_ms: int | None = None
        # vehicle
        self._sysid: int | None = None
        self._flavor: Flavor | None = None
        self._connected = False
        self._armed = False
        self._custom_mode = 0
        self._base_mode = 0
        self._mode: FlightMode | None = None
        self._landed = LandedState.UNDEFINED
        self._prearm_ok = False
        self._sys_status_seen = False
        self._ready = False
        self._sample: Sample | None = None
        self._sample_interval_ms = 0
        self._sample_vehicle_s: float | None = None
        self._attitude: Attitude | None = None
        self._battery: Battery | None = None
        self._home: Home | None = None
        self._global: GlobalPosition | None = None

    # =========================================================================================================
    # output
    # =========================================================================================================
    def take_frames(self) -> list[bytes]:
        """Encoded frames to send, oldest first (one UDP datagram each)."""
        out, self._frames = self._frames, []
        return out

    def take_events(self) -> list[LinkEvent]:
        out, self._events = self._events, []
        return out

    def _send(self, msg: MAVLinkMessage) -> None:
        self._frames.append(self.codec.encode(msg))

    # =========================================================================================================
    # state
    # =========================================================================================================
    @property
    def sysid(self) -> int | None:
        return self._sysid

    @property
    def flavor(self) -> Flavor | None:
        return self._flavor

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def ready(self) -> bool:
        return self._ready

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> FlightMode | None:
        return self._mode

    @property
    def sample(self) -> Sample | None:
        return self._sample

    @property
    def vehicle_time_s(self) -> float | None:
        return self._vehicle_s

    def state(self) -> VehicleState:
        return VehicleState(
            sysid=self._sysid, flavor=self._flavor, connected=self._connected, armed=self._armed,
            mode=self._mode, custom_mode=self._custom_mode, landed_state=self._landed, ready=self._ready,
            prearm_ok=self._prearm_ok, sample=self._sample, attitude=self._attitude, battery=self._battery,
            home=self._home, global_position=self._global, vehicle_time_s=self._vehicle_s)

    def _sample_fresh(self) -> bool:
        return (self._sample_vehicle_s is not None and self._vehicle_s is not None
                and self._vehicle_s - self._sample_vehicle_s <= 1.0)

    def _own_sysid(self) -> int:
        return int(self.codec.mav.srcSystem)

    # =========================================================================================================
    # time
    # =========================================================================================================
    def _deadline(self, duration_s: float) -> Deadline:
        if self._vehicle_s is None:
            return Deadline(None, self._wall_s + duration_s)
        return Deadline(self._vehicle_s + duration_s, self._wall_s + duration_s * self.config.wall_timeout_factor)

    def _expired(self, d: Deadline) -> bool:
        if d.vehicle_s is None and self._vehicle_s is not None:
            # Made before the vehicle clock was known: from now on the rest of it runs on vehicle time.
            remaining = max(0.0, d.wall_s - self._wall_s)
            d.vehicle_s = self._vehicle_s + remaining
            d.wall_s = self._wall_s + remaining * self.config.wall_timeout_factor
        if d.vehicle_s is not None and self._vehicle_s is not None and self._vehicle_s >= d.vehicle_s - 1e-9:
            return True
        return self._wall_s >= d.wall_s
