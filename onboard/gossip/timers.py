"""Timers and back-off of the gossip core: its configuration, the re-publish back-off, and the loss estimate
that decides between relaying and waiting.

The core never reads a clock: these are durations of the adapter's wall clock, compared with the ``now``
it is given. Message loss is estimated from gaps in peers' publish counters (:class:`LossEstimate`); above
``relay_loss`` the core relays peers' facts and re-publishes at the lossy rate.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["RESEND_BACKOFF_DOUBLINGS", "GossipConfig", "LossEstimate", "backoff_s"]

_SEQ_WINDOW = 64
RESEND_BACKOFF_DOUBLINGS = 4  # re-publish intervals back off to at most 16x resend_busy_s / resend_lossy_s


@dataclass(frozen=True, slots=True)
class GossipConfig:
    """Timers of the gossip layer (seconds of the adapter's wall clock).

    Attributes
    ----------
    relay_delay_s : float
        When losses are observed (:attr:`~onboard.gossip.consensus.GossipNode.loss_estimate` ≥
        ``relay_loss``), a state that only learnt peers' facts (no own round closed, no own bid or hash) is
        re-published this long later, unless an own publish carried the facts first. Without losses
        nothing is relayed: in a lossless round every drone publishes exactly once (its award and next bid).
    relay_loss : float
        Estimated message loss (from gaps in peers' publish counters) above which relays are sent.
    resend_busy_s : float
        While this drone's epoch is not agreed, re-publish the state when nothing was published for this
        long (loss recovery of last resort; never fires while the auction progresses). Doubles with every
        such re-publish until the drone's own auction moves again, up to 16× (``RESEND_BACKOFF_DOUBLINGS``).
    resend_lossy_s : float
        The same while losses are observed (the only recovery between two drones, which have nobody to
        relay for them).
    resend_idle_s : float
        Full-state and progress re-publish period once agreed (late and lossy peers still converge).
    record_resend_s : float
        Epoch record re-publish period.
    record_min_interval_s : float
        Least time between two record publishes triggered by peers seen on other records.
    join_timeout_s : float
        A member not alive in this drone's view this long after the epoch started (and not seen leaving
        during it, which drops it at once) is treated as lost (new epoch without it).
    agree_timeout_s : float
        Timeout fallback: fly the own result this long after finishing if not every hash was seen.
    max_pending : int
        Gossip states kept for records not known yet.
    """

    relay_delay_s: float = 0.005
    relay_loss: float = 0.02
    resend_busy_s: float = 0.05
    resend_lossy_s: float = 0.015
    resend_idle_s: float = 0.5
    record_resend_s: float = 1.0
    record_min_interval_s: float = 0.02
    join_timeout_s: float = 10.0
    agree_timeout_s: float = 5.0
    max_pending: int = 256

    def __post_init__(self) -> None:
        for name in (
            "relay_delay_s",
            "resend_busy_s",
            "resend_lossy_s",
            "resend_idle_s",
            "record_resend_s",
            "join_timeout_s",
            "agree_timeout_s",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.record_min_interval_s < 0 or self.max_pending < 1:
            raise ValueError("record_min_interval_s must be >= 0 and max_pending >= 1")


def backoff_s(base_s: float, stalled: int) -> float:
    """The re-publish interval after ``stalled`` timer re-publishes without progress: ``base_s`` doubled each
    time, up to ``2 ** RESEND_BACKOFF_DOUBLINGS`` times.

    Exponential backoff while the auction waits: a round waits for the slowest member's bid, and on a
    starved machine (20 drones on 2 cores: rounds of ~1 s) fixed 50 ms re-publishes of unchanged
    states flooded every peer with duplicates to decode, slowing the round they were waiting for.
    """
    return base_s * (2.0 ** min(stalled, RESEND_BACKOFF_DOUBLINGS))


class LossEstimate:
    """Fraction of peers' state messages missed recently, from gaps in their publish counters."""

    __slots__ = ("_lost", "_peer_seq", "_rx")

    def __init__(self) -> None:
        self._peer_seq: dict[int, set[int]] = {}  # recent publish counters seen per peer
        self._rx = 0.0  # decayed counts of received and missed peer states (loss estimate)
        self._lost = 0.0

    @property
    def fraction(self) -> float:
        total = self._rx + self._lost
        return self._lost / total if total >= 4 else 0.0

    def count(self, sender: int, seq: int) -> None:
        """Loss estimate from gaps in a peer's publish counter (late arrivals and duplicates handled)."""
        window = self._peer_seq.get(sender)
        if window is None:
            self._peer_seq[sender] = {seq}
            self._rx += 1
            return
        last = max(window)
        if seq > last:
            self._lost += seq - last - 1
            self._rx += 1
            window.add(seq)
            if len(window) > _SEQ_WINDOW:
                window.difference_update([x for x in window if x <= seq - _SEQ_WINDOW])
        elif seq in window:
            return  # duplicate
        elif last - seq < _SEQ_WINDOW:
            self._lost = max(0.0, self._lost - 1)  # a late arrival counted as lost before
            self._rx += 1
            window.add(seq)
        elif last - seq > 1000:  # the sender restarted
            self._peer_seq[sender] = {seq}
        if self._rx + self._lost > 400:  # decay: the estimate follows the recent past
            self._rx *= 0.5
            self._lost *= 0.5


class RecordSchedule:
    """When the epoch record is published: every ``record_resend_s``, and on demand (a peer seen on another
    record) at most once per ``record_min_interval_s``: a demand inside that interval waits for its end."""

    __slots__ = ("_config", "last_s", "next_s", "wanted")

    def __init__(self, config: GossipConfig) -> None:
        self._config = config
        self.next_s = 0.0  # the periodic re-publish
        self.last_s = -1e18  # the last publish
        self.wanted = False  # a demand is waiting for the least interval to pass

    def publish(self, now: float, *, force: bool = False) -> bool:
        """Whether to publish the record now (``force``: whatever the least interval); a refusal is kept."""
        if not force and now < self.last_s + self._config.record_min_interval_s:
            self.wanted = True
            return False
        self.wanted = False
        self.last_s = now
        self.next_s = now + self._config.record_resend_s
        return True

    def due(self, now: float) -> bool:
        return now >= self.next_s or (self.wanted and now >= self.last_s + self._config.record_min_interval_s)

    def deadline(self) -> float:
        if self.wanted:
            return min(self.next_s, self.last_s + self._config.record_min_interval_s)
        return self.next_s
