"""Gossip states on the bus: a drone's auction facts for one epoch, trimmed, and their wire form.

A :class:`GossipState` wraps the :class:`~onboard.allocation.auction.StateMessage` of the sender's auction
replica. Decoding checks its structural invariants (closed rounds contiguous from ``closed_from``, bids
sorted, unique and for open rounds, hashes sorted by drone); :func:`state_without_seq` lets a receiver
recognise an unchanged re-publish without decoding it.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import msgpack

from onboard.allocation.messages import Award, Bid, BidItem, RoundAward, StateMessage
from onboard.gossip.bus_wire import (
    _U31_MAX,
    SCHEMA_VERSION,
    BusProtocolError,
    Kind,
    _digest,
    _drone_id,
    _ids,
    _int,
    _list,
    _nat,
)


@dataclass(frozen=True, slots=True)
class GossipState:
    """A drone's gossip for one epoch: its :class:`~onboard.allocation.auction.StateMessage`, possibly trimmed.

    Attributes
    ----------
    state : StateMessage
        The facts. ``state.closed`` holds the sender's closed rounds ``closed_from .. round_index − 1``
        (all of them when ``closed_from`` is 0); older rounds are left out when every peer is known to
        have closed them already.
    round_index : int
        The sender's first round not closed.
    closed_from : int
        First round included in ``state.closed``.
    seq : int
        The sender's publish counter (receivers estimate loss from the gaps; restarts begin again at 1).
    """

    state: StateMessage
    round_index: int
    closed_from: int = 0
    seq: int = 0

    @property
    def sender_id(self) -> int:
        return self.state.sender_id


def _enc_state(g: GossipState) -> list[object]:
    s = g.state
    return [
        s.epoch,
        s.inputs_digest,
        s.sender_id,
        g.seq,
        g.round_index,
        g.closed_from,
        [
            [a.round_index, [[x.waypoint_id, x.drone_id, x.cost_us, x.position] for x in a.awards], list(a.passes)]
            for a in s.closed
        ],
        [[b.round_index, b.drone_id, [[i.waypoint_id, i.cost_us, i.position] for i in b.items]] for b in s.bids],
        [[d, h] for d, h in s.hashes],
    ]


_STATE_FIELDS = 9  # the body of a state message (_enc_state / _dec_state)
_STATE_SEQ_INDEX = 5  # [version, kind, epoch, inputs_digest, sender, seq, ...]


def state_without_seq(payload: bytes) -> tuple[int, bytes] | None:
    """``(seq, the payload with its seq cut out)`` for a payload shaped like a state message, else None.

    Re-publishes of one state differ only in the publish counter ``seq``: a receiver that keeps the rest of
    the last state it decoded from a sender recognises a repeat by one bytes comparison instead of decoding it
    again (a full 200-round state costs milliseconds, and every drone re-publishes its state every second).
    Only the header is unpacked here; anything odd returns None and the caller decodes as usual.
    """
    try:
        unpacker = msgpack.Unpacker(raw=False, max_buffer_size=len(payload) + 1)
        unpacker.feed(payload)
        if unpacker.read_array_header() != 2 + _STATE_FIELDS:
            return None
        if unpacker.unpack() != SCHEMA_VERSION or unpacker.unpack() != Kind.STATE.value:
            return None
        for _ in range(_STATE_SEQ_INDEX - 2):
            unpacker.skip()
        seq_at = unpacker.tell()
        seq = unpacker.unpack()
        rest_at = unpacker.tell()
    except (ValueError, TypeError, msgpack.UnpackException):
        return None
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        return None
    return seq, payload[:seq_at] + payload[rest_at:]


def _dec_state(value: object, where: str) -> GossipState:
    fields = _list(value, where, _STATE_FIELDS)
    epoch, digest, sender, seq, round_index, closed_from, closed_v, bids_v, hashes_v = fields
    r_end = _int(round_index, f"{where}.round_index", 0, _U31_MAX)
    r0 = _int(closed_from, f"{where}.closed_from", 0, _U31_MAX)
    if r0 > r_end:
        raise BusProtocolError(f"{where}.closed_from: {r0} is after round_index {r_end}")
    closed_list = _list(closed_v, f"{where}.closed")
    if len(closed_list) != r_end - r0:
        raise BusProtocolError(f"{where}.closed: expected rounds {r0}..{r_end - 1}, got {len(closed_list)} rounds")
    closed = []
    for k, c in enumerate(closed_list):
        w = f"{where}.closed[{k}]"
        r, awards_v, passes_v = _list(c, w, 3)
        ri = _int(r, f"{w}.round", 0, _U31_MAX)
        if ri != r0 + k:
            raise BusProtocolError(f"{w}.round: expected {r0 + k}, got {ri}")
        awards = []
        for j, a in enumerate(_list(awards_v, f"{w}.awards")):
            wa = f"{w}.awards[{j}]"
            wid, did, cost, pos = _list(a, wa, 4)
            awards.append(
                Award(
                    _int(wid, f"{wa}.waypoint_id"),
                    _drone_id(did, f"{wa}.drone_id"),
                    _nat(cost, f"{wa}.cost_us"),
                    _int(pos, f"{wa}.position", 0, _U31_MAX),
                )
            )
        passes = _ids(passes_v, f"{w}.passes")
        closed.append(RoundAward(ri, tuple(awards), passes))
    bids = []
    for k, b in enumerate(_list(bids_v, f"{where}.bids")):
        w = f"{where}.bids[{k}]"
        r, did, items_v = _list(b, w, 3)
        items = []
        for j, it in enumerate(_list(items_v, f"{w}.items")):
            wi = f"{w}.items[{j}]"
            wid, cost, pos = _list(it, wi, 3)
            items.append(
                BidItem(
                    _int(wid, f"{wi}.waypoint_id"),
                    _nat(cost, f"{wi}.cost_us"),
                    _int(pos, f"{wi}.position", 0, _U31_MAX),
                )
            )
        bid = Bid(_int(r, f"{w}.round", 0, _U31_MAX), _drone_id(did, f"{w}.drone_id"), tuple(items))
        if bid.round_index < r_end:
            raise BusProtocolError(f"{w}.round: bid for round {bid.round_index}, which the sender has closed")
        bids.append(bid)
    keys = [(b.round_index, b.drone_id) for b in bids]
    if any(a >= b for a, b in pairwise(keys)):
        raise BusProtocolError(f"{where}.bids: (round, drone) must be strictly increasing")
    hashes = []
    for k, h in enumerate(_list(hashes_v, f"{where}.hashes")):
        w = f"{where}.hashes[{k}]"
        did, hx = _list(h, w, 2)
        hashes.append((_drone_id(did, f"{w}[0]"), _digest(hx, f"{w}[1]")))
    if any(a[0] >= b[0] for a, b in pairwise(hashes)):
        raise BusProtocolError(f"{where}.hashes: drone ids must be strictly increasing")
    state = StateMessage(
        epoch=_int(epoch, f"{where}.epoch", 0, _U31_MAX),
        inputs_digest=_digest(digest, f"{where}.inputs_digest"),
        sender_id=_drone_id(sender, f"{where}.sender"),
        closed=tuple(closed),
        bids=tuple(bids),
        hashes=tuple(hashes),
    )
    return GossipState(state, r_end, r0, _nat(seq, f"{where}.seq"))
