"""Injected faults on a simulated vehicle's MAVLink link, with no I/O: seeded, on vehicle time, lockstep-safe.

The vehicle's server asks `LinkFaultInjector` about every frame it sends and every message it receives
(`simvehicle.mavlink.server.VehicleServer.link_fault`; `simvehicle.faults.install` puts it there). Decisions
are a hash of the seed, the vehicle, the direction and the frame's vehicle time (never a shared random
stream, whose draws would depend on how messages interleave), so a lockstep run replays the same losses at
the same ticks.

Lockstep stays exact: a position sample the vehicle drops is never waited for (it is not "published"), and
a setpoint answer lost on the way in still counts as answered for the clock (the drone did answer; the radio
lost it), so the world neither stalls on its grace period nor depends on wall-clock timing. Latency applies
to vehicle → onboard frames: a frame sent at vehicle time t leaves at t + latency, and the lockstep waits
for the answer to the sample that actually left.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from skybid.scenario import LinkFaults

_MASK64 = (1 << 64) - 1
OUT, IN = 0, 1


def _mix(x: int) -> int:
    """splitmix64 finaliser: a fast, well-spread 64-bit hash step."""
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


def unit_hash(*parts: int) -> float:
    """A uniform number in [0, 1) determined by ``parts`` alone."""
    h = 0
    for p in parts:
        h = _mix(h ^ (p & _MASK64))
    return (h >> 11) / float(1 << 53)


@dataclass(slots=True)
class LinkFaultStats:
    dropped_out: int = 0  # frames the vehicle sent that were lost
    dropped_in: int = 0  # messages to the vehicle that were lost
    outage_out: int = 0  # of which in an outage
    outage_in: int = 0
    delayed: int = 0

    def as_dict(self) -> dict[str, int]:
        return {"dropped_out": self.dropped_out, "dropped_in": self.dropped_in, "outage_out": self.outage_out,
                "outage_in": self.outage_in, "delayed": self.delayed}


@dataclass(frozen=True, slots=True)
class Delayed:
    due_s: float
    channel: object  # the server's channel the frame goes out on
    msgid: int
    sent_ms: int  # vehicle time the frame was made (its time_boot_ms)
    frame: bytes


class LinkFaultInjector:
    """Loss, latency and outages of one vehicle's link (every channel of it)."""

    def __init__(self, spec: LinkFaults, seed: int) -> None:
        self.spec = spec
        self.seed = seed
        self.stats = LinkFaultStats()
        self.delayed: deque[Delayed] = deque()
        self._last_key: tuple[int, int] = (-1, -1)
        self._repeat = 0
        self._in_counts: dict[int, int] = {}

    def in_outage(self, t_s: float) -> bool:
        return any(a <= t_s < b for a, b in self.spec.outages)

    def _lost(self, direction: int, *key: int) -> bool:
        loss = self.spec.loss_frac
        return loss > 0 and unit_hash(self.seed, self.spec.drone_id, direction, *key) < loss

    def outbound(self, channel: object, msgid: int, now_s: float, frame: bytes) -> bytes | None:
        """The frame to send now on ``channel``, or None (lost, or queued for later: see `release`)."""
        t_ms = int(round(now_s * 1000))
        if self.in_outage(now_s):
            self.stats.dropped_out += 1
            self.stats.outage_out += 1
            return None
        key = (msgid, t_ms)
        # The same message twice in one tick (several channels, repeated events): told apart by their order.
        self._repeat = self._repeat + 1 if key == self._last_key else 0
        self._last_key = key
        if self._lost(OUT, msgid, t_ms, self._repeat):
            self.stats.dropped_out += 1
            return None
        if self.spec.latency_s > 0:
            self.stats.delayed += 1
            self.delayed.append(Delayed(now_s + self.spec.latency_s, channel, msgid, t_ms, frame))
            return None
        return frame

    def release(self, now_s: float) -> list[Delayed]:
        """Delayed frames due by ``now_s``, in the order they were sent (dropped if due in an outage)."""
        out: list[Delayed] = []
        q = self.delayed
        while q and q[0].due_s <= now_s + 1e-9:
            d = q.popleft()
            if self.in_outage(now_s):
                self.stats.dropped_out += 1
                self.stats.outage_out += 1
                continue
            out.append(d)
        return out

    def inbound(self, msgid: int, time_boot_ms: int | None, now_s: float) -> bool:
        """True if this received message is lost."""
        if self.in_outage(now_s):
            self.stats.dropped_in += 1
            self.stats.outage_in += 1
            return True
        if time_boot_ms is None:  # no timestamp: the n-th message of this kind
            n = self._in_counts.get(msgid, 0)
            self._in_counts[msgid] = n + 1
            lost = self._lost(IN, msgid, -1, n)
        else:
            lost = self._lost(IN, msgid, time_boot_ms, 0)
        if lost:
            self.stats.dropped_in += 1
        return lost
