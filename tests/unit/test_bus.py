"""Bus keys and wire schema: round trips (hypothesis), golden bytes, every malformed variant rejected clearly."""

from __future__ import annotations

import contextlib
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.allocation.epoch import AllocatorConfig, AllocatorKind, EpochInputs, inputs_digest
from onboard.allocation.instance import Battery, Drone, Instance, Obstacle, Waypoint
from onboard.allocation.messages import Award, Bid, BidItem, RemoteProtocolError, RoundAward, StateMessage
from onboard.gossip import bus
from onboard.gossip.bus import (
    GROUND,
    SCHEMA_VERSION,
    BusProtocolError,
    EpochReason,
    EpochRecord,
    GossipState,
    Progress,
    Snapshot,
    TaskAnnounce,
    Topic,
    decode,
    decode_sample,
    encode,
    key,
    parse_key,
    record_digest,
    state_without_seq,
)
from tests.unit.test_architecture import IO_MODULES, uses

ROOT = Path(__file__).resolve().parents[2]
D = "0123456789abcdef0123456789abcdef"

# ----------------------------------------------------------------------------------------------------
# Strategies
# ----------------------------------------------------------------------------------------------------

ids = st.integers(0, 2**31 - 1)
wids = st.integers(-(2**63), 2**63 - 1)
nat = st.integers(0, 2**63 - 1)
small = st.integers(0, 2**31 - 1)
coord = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord, coord)
digest = st.text("0123456789abcdef", min_size=32, max_size=32)


@st.composite
def gossip_states(draw: st.DrawFn) -> GossipState:
    closed_from = draw(st.integers(0, 50))
    n_closed = draw(st.integers(0, 5))
    r = closed_from + n_closed
    closed = tuple(
        RoundAward(
            closed_from + k,
            tuple(Award(draw(wids), draw(ids), draw(nat), draw(small)) for _ in range(draw(st.integers(0, 3)))),
            tuple(sorted(draw(st.sets(ids, max_size=3)))),
        )
        for k in range(n_closed)
    )
    bid_keys = sorted(draw(st.sets(st.tuples(st.integers(r, r + 3), ids), max_size=5)))
    bids = tuple(
        Bid(rr, did, tuple(BidItem(draw(wids), draw(nat), draw(small)) for _ in range(draw(st.integers(0, 3)))))
        for rr, did in bid_keys
    )
    hashes = tuple(sorted(draw(st.dictionaries(ids, digest, max_size=4)).items()))
    msg = StateMessage(draw(small), draw(digest), draw(ids), closed, bids, hashes)
    return GossipState(msg, r, closed_from, draw(nat))


@st.composite
def instances(draw: st.DrawFn) -> Instance:
    n = draw(st.integers(1, 4))
    drone_ids = draw(st.lists(ids, min_size=n, max_size=n, unique=True))
    drones = []
    for did in drone_ids:
        battery = draw(
            st.one_of(
                st.none(),
                st.builds(
                    lambda cap, frac: Battery(cap, cap * frac, 0.1 * cap, 0.001, 0.0002, 0.01),
                    st.floats(0.5, 10.0),
                    st.floats(0.0, 1.0),
                ),
            )
        )
        drones.append(Drone(did, draw(point), draw(point), draw(st.floats(0.1, 30.0)), battery))
    waypoints = tuple(Waypoint(w, draw(point)) for w in draw(st.lists(wids, max_size=6, unique=True)))
    # Obstacles far from every drone (a drone inside an obstacle is an invalid instance).
    obstacles = tuple(
        Obstacle((5e6 + 10.0 * k, 0.0, 0.0), draw(st.floats(0.1, 5.0))) for k in range(draw(st.integers(0, 2)))
    )
    return Instance(tuple(drones), waypoints, obstacles, draw(st.booleans()), draw(st.floats(0.0, 2.0)))


configs = st.one_of(
    st.builds(AllocatorConfig.auction, local_search=st.booleans()),
    st.builds(AllocatorConfig.chaos_bid, horizon=st.integers(1, 5), j_from_route_end=st.booleans()),
    st.builds(AllocatorConfig, max_moves=st.integers(0, 1000)),
)


@st.composite
def records(draw: st.DrawFn) -> EpochRecord:
    inst = draw(instances())
    wp = [w.waypoint_id for w in inst.waypoints]
    locked: list[tuple[int, tuple[int, ...]]] = []
    for d in inst.drones:
        take = draw(st.booleans())
        if wp and take:
            locked.append((d.drone_id, (wp.pop(),)))
    inputs = EpochInputs(draw(small), inst, draw(configs), tuple(locked))
    requests = tuple(sorted((d, draw(st.integers(-5, 2**62)), draw(nat)) for d in draw(st.sets(ids, max_size=3))))
    return EpochRecord(inputs, draw(st.sampled_from(list(EpochReason))), draw(ids), draw(nat), requests)


progresses = st.builds(
    Progress,
    drone_id=ids,
    incarnation=st.integers(-(2**63), 2**63 - 1),
    seq=nat,
    pos_enu_m=point,
    charge_ah=st.one_of(st.none(), st.floats(0.0, 100.0)),
    visited=st.sets(wids, max_size=5).map(lambda s: tuple(sorted(s))),
    released=st.sets(wids, max_size=5).map(lambda s: tuple(sorted(s))),
    leaving=st.booleans(),
    request=nat,
    target=st.one_of(st.none(), wids),
)

tasks = st.builds(
    TaskAnnounce,
    seq=st.integers(1, 2**63 - 1),
    waypoints=st.lists(st.tuples(wids, point), max_size=5, unique_by=lambda t: t[0]).map(
        lambda ws: tuple(Waypoint(w, p) for w, p in ws)
    ),
)


@st.composite
def snapshots(draw: st.DrawFn) -> Snapshot:
    sender = draw(ids)
    state = draw(st.one_of(st.none(), gossip_states()))
    if state is not None:
        state = replace(state, state=replace(state.state, sender_id=sender))
    return Snapshot(
        sender, draw(records()), state, tuple(draw(st.lists(progresses, max_size=3))), draw(st.one_of(st.none(), tasks))
    )


poses = st.builds(bus.Pose, drone_id=ids, time_boot_ms=nat, pos_enu_m=point, vel_enu_m_s=point,
                  avoiding=st.booleans())

messages = st.one_of(gossip_states(), records(), progresses, tasks, snapshots(), poses)


# ----------------------------------------------------------------------------------------------------
# Round trips
# ----------------------------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(msg=messages)
def test_decode_inverts_encode(msg: bus.BusMessage) -> None:
    payload = encode(msg)
    assert decode(payload) == msg
    assert encode(decode(payload)) == payload  # canonical


@settings(max_examples=100, deadline=None)
@given(record=records())
def test_record_digests_survive_the_wire(record: EpochRecord) -> None:
    back = decode(encode(record))
    assert isinstance(back, EpochRecord)
    assert inputs_digest(back.inputs) == inputs_digest(record.inputs)  # floats bit for bit
    assert record_digest(back) == record_digest(record)


def test_record_digest_depends_on_every_part() -> None:
    inst = Instance((Drone(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0),), (Waypoint(5, (1.0, 2.0, 3.0)),))
    base = EpochRecord(EpochInputs(1, inst), EpochReason.MEMBERSHIP, 1, 0, ())
    variants = [
        replace(base, reason=EpochReason.REQUEST),
        replace(base, proposer=2),
        replace(base, tasks_seq=1),
        replace(base, requests=((1, 0, 1),)),
        replace(base, inputs=replace(base.inputs, epoch=2)),
        replace(base, inputs=replace(base.inputs, config=AllocatorConfig.chaos_bid())),
        replace(base, inputs=EpochInputs(1, replace(inst, waypoints=(Waypoint(5, (1.0, 2.0, 3.0000000000000004)),)))),
    ]
    digests = {record_digest(v) for v in variants} | {record_digest(base)}
    assert len(digests) == len(variants) + 1


def test_golden_bytes_of_schema_v2() -> None:
    # Contract: changing these bytes is a schema change (bump SCHEMA_VERSION and document it).
    progress = Progress(7, 3, 2, (1.5, -2.0, 10.0), None, (4, 9), (), False, 1, 9)
    assert encode(progress).hex() == (
        "9c0203070302" + "93cb3ff8000000000000cbc000000000000000cb4024000000000000" + "c0920409" + "90c20109"
    )
    state = GossipState(
        StateMessage(0, D, 2, (RoundAward(4, (Award(11, 2, 5_000_000, 0),), (3,)),), (), ((2, D),)), 5, 4, 9
    )
    assert encode(state).hex() == (
        "9b0201" + "00" + "d920" + D.encode().hex() + "02" + "09" + "05" + "04"
        "91" + "93" + "04" + "91" + "94" + "0b" + "02" + "ce004c4b40" + "00" + "91" + "03"
        "90" + "91" + "92" + "02" + "d920" + D.encode().hex()
    )
    # v2: the pose carries whether the drone's own barrier filter flies it (a trailing boolean).
    pose = bus.Pose(3, 1200, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), True)
    zero = "cb" + "00" * 8  # float64 0.0
    assert encode(pose).hex() == (
        "97" + "02" + "06" + "03" + "cd04b0" + "93" + "cb3ff0000000000000" + zero * 2 + "93" + zero * 3 + "c3"
    )
    assert SCHEMA_VERSION == 2


# ----------------------------------------------------------------------------------------------------
# Keys
# ----------------------------------------------------------------------------------------------------


def test_key_builders_and_parser_agree() -> None:
    assert key("m-1", 7, Topic.STATE) == "skybid/m-1/7/state"
    assert key("m-1", GROUND, Topic.TASKS) == "skybid/m-1/ground/tasks"
    assert bus.key_pattern("m-1", Topic.ALIVE) == "skybid/m-1/*/alive"
    assert bus.mission_pattern("m-1") == "skybid/m-1/**"
    for node in (0, 7, 2**31 - 1, GROUND):
        for topic in Topic:
            assert parse_key(key("m.x_1", node, topic), "m.x_1") == (node, topic)


@pytest.mark.parametrize(
    ("key_expr", "message"),
    [
        ("skybid/other/1/state", "foreign mission 'other'"),
        ("zenoh/m/1/state", "expected skybid/<mission>/<node>/<topic>"),
        ("skybid/m/1/state/extra", "expected skybid/<mission>/<node>/<topic>"),
        ("skybid/m/01/state", "node must be a drone id"),
        ("skybid/m/-1/state", "node must be a drone id"),
        ("skybid/m/2147483648/state", "node must be a drone id"),
        ("skybid/m/one/state", "node must be a drone id"),
        ("skybid/m/1/bids", "unknown topic 'bids'"),
    ],
)
def test_parse_key_rejects_foreign_and_malformed_keys(key_expr: str, message: str) -> None:
    with pytest.raises(BusProtocolError, match=message):
        parse_key(key_expr, "m")


@pytest.mark.parametrize("mission", ["", "a/b", "a*", "x" * 65, "..", "é"])
def test_invalid_mission_ids(mission: str) -> None:
    with pytest.raises(ValueError, match="mission id"):
        key(mission, 1, Topic.STATE)


@pytest.mark.parametrize("node", [-1, 2**31, True, "Ground", 1.0])
def test_invalid_nodes(node: Any) -> None:
    with pytest.raises(ValueError, match="node must be"):
        key("m", node, Topic.STATE)


# ----------------------------------------------------------------------------------------------------
# Malformed payloads
# ----------------------------------------------------------------------------------------------------


def _state_body(**over: Any) -> list[Any]:
    fields = {
        "epoch": 0,
        "digest": D,
        "sender": 2,
        "seq": 1,
        "round": 5,
        "closed_from": 4,
        "closed": [[4, [[11, 2, 5_000_000, 0]], [3]]],
        "bids": [[5, 1, [[12, 7, 0]]], [5, 2, []]],
        "hashes": [[1, D], [2, D]],
    }
    fields.update(over)
    return list(fields.values())


V = SCHEMA_VERSION


def _pack(*items: Any) -> bytes:
    out: bytes = msgpack.packb(list(items), use_bin_type=True)
    return out


GOOD_RECORD = encode(
    EpochRecord(
        EpochInputs(
            1,
            Instance(
                (Drone(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 2.0), Drone(2, (5.0, 0.0, 0.0), (5.0, 0.0, 0.0), 2.0)),
                (Waypoint(1, (1.0, 1.0, 0.0)),),
            ),
        ),
        EpochReason.MEMBERSHIP,
        1,
    )
)


def _record_body(path: list[int], value: Any) -> bytes:
    doc = msgpack.unpackb(GOOD_RECORD)
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return _pack(*doc)


MALFORMED: list[tuple[str, bytes, str]] = [
    ("empty", b"", "payload: not msgpack"),
    ("reserved byte", b"\xc1", "payload: not msgpack"),
    ("truncated", encode(Progress(1))[:-3], "payload: not msgpack"),
    ("trailing bytes", encode(Progress(1)) + b"\x00", "payload: trailing bytes"),
    ("not utf-8", b"\x93\x01\x03\xa2\xff\xfe", "payload: not msgpack"),
    ("a map", msgpack.packb({"v": 1}), "payload: expected a list [version, kind, ...]"),
    ("a scalar", msgpack.packb(1), "payload: expected a list"),
    ("no kind", _pack(1), "payload: expected a list"),
    ("newer version", _pack(3, 1, *_state_body()), "payload: unsupported schema version 3 (this build speaks 2)"),
    ("older version", _pack(1, 1, *_state_body()), "payload: unsupported schema version 1 (this build speaks 2)"),
    ("version as text", _pack("1", 1), "payload.version: expected an integer"),
    ("version as bool", _pack(True, 1), "payload.version: expected an integer"),
    ("unknown kind", _pack(V, 99), "payload.kind: expected one of 1 (state)"),
    ("kind as bool", _pack(V, True), "payload.kind"),
    ("ext type", _pack(V, 1, msgpack.ExtType(5, b"x")), "state: expected a list of 9"),
    ("state: missing field", _pack(V, 1, *_state_body()[:-1]), "state: expected a list of 9"),
    ("state: extra field", _pack(V, 1, *_state_body(), 0), "state: expected a list of 9"),
    ("state: bad digest", _pack(V, 1, *_state_body(digest="XYZ")), "state.inputs_digest: expected 32 lowercase hex"),
    ("state: upper-case digest", _pack(V, 1, *_state_body(digest=D.upper())), "state.inputs_digest"),
    ("state: digest as bytes", _pack(V, 1, *_state_body(digest=D.encode())), "state.inputs_digest"),
    ("state: negative epoch", _pack(V, 1, *_state_body(epoch=-1)), "state.epoch: expected an integer in 0.."),
    ("state: sender too large", _pack(V, 1, *_state_body(sender=2**31)), "state.sender: expected an integer in"),
    ("state: sender as float", _pack(V, 1, *_state_body(sender=2.0)), "state.sender: expected an integer"),
    ("state: seq negative", _pack(V, 1, *_state_body(seq=-1)), "state.seq: expected an integer >= 0"),
    ("state: closed_from after round", _pack(V, 1, *_state_body(closed_from=6)), "state.closed_from: 6 is after"),
    ("state: round gap", _pack(V, 1, *_state_body(closed_from=3)), "state.closed: expected rounds 3..4, got 1"),
    (
        "state: rounds not contiguous",
        _pack(V, 1, *_state_body(closed_from=3, closed=[[3, [], []], [5, [], []]])),
        "state.closed[1].round: expected 4, got 5",
    ),
    (
        "state: negative cost",
        _pack(V, 1, *_state_body(closed=[[4, [[11, 2, -5, 0]], []]])),
        "state.closed[0].awards[0].cost_us: expected an integer >= 0, got -5",
    ),
    (
        "state: award too short",
        _pack(V, 1, *_state_body(closed=[[4, [[11, 2, 5]], []]])),
        "state.closed[0].awards[0]: expected a list of 4",
    ),
    (
        "state: passes unsorted",
        _pack(V, 1, *_state_body(closed=[[4, [], [3, 1]]])),
        "state.closed[0].passes: ids must be strictly increasing",
    ),
    (
        "state: bid for a closed round",
        _pack(V, 1, *_state_body(bids=[[4, 1, []]])),
        "state.bids[0].round: bid for round 4, which the sender has closed",
    ),
    (
        "state: bids unsorted",
        _pack(V, 1, *_state_body(bids=[[5, 2, []], [5, 1, []]])),
        "state.bids: (round, drone) must be strictly increasing",
    ),
    (
        "state: duplicate bid",
        _pack(V, 1, *_state_body(bids=[[5, 1, []], [5, 1, []]])),
        "state.bids: (round, drone) must be strictly increasing",
    ),
    (
        "state: item with text cost",
        _pack(V, 1, *_state_body(bids=[[5, 1, [[12, "7", 0]]]])),
        "state.bids[0].items[0].cost_us: expected an integer",
    ),
    ("state: huge int", _pack(V, 1, *_state_body(bids=[[5, 1, [[12, 2**64 - 1, 0]]]])), "cost_us: expected an integer"),
    (
        "state: duplicate hash",
        _pack(V, 1, *_state_body(hashes=[[1, D], [1, D]])),
        "state.hashes: drone ids must be strictly increasing",
    ),
    ("state: hash not hex", _pack(V, 1, *_state_body(hashes=[[1, "g" * 32]])), "state.hashes[0][1]: expected 32"),
    ("record: bad allocator", _record_body([2, 6, 0], "cbba"), "epoch.inputs.config[0]: expected 'auction'"),
    ("record: horizon 0", _record_body([2, 6, 2], 0), "epoch.inputs.config[2]: expected an integer in 1.."),
    ("record: unknown reason", _record_body([3], "whim"), "epoch.reason: expected one of start, membership"),
    ("record: duplicate drone", _record_body([2, 1, 1, 0], 1), "epoch.inputs: drones: duplicate id 1"),
    ("record: speed 0", _record_body([2, 1, 0, 3], 0.0), "speed_m_s must be > 0"),
    ("record: NaN position", _record_body([2, 1, 0, 1, 0], float("nan")), "epoch.inputs.drones[0].position[0]"),
    ("record: inf margin", _record_body([2, 5], float("inf")), "epoch.inputs.obstacle_margin_m: expected a finite"),
    ("record: drone in obstacle", _record_body([2, 3], [[0.0, 0.0, 0.0, 1.0]]), "lies inside obstacles[0]"),
    ("record: locked twice", _record_body([2, 7], [[1, [1]], [1, [1]]]), "epoch.inputs.locked: a drone appears twice"),
    ("record: requests unsorted", _record_body([6], [[2, 0, 1], [1, 0, 1]]), "epoch.requests: drone ids must be"),
    ("record: rtb not bool", _record_body([2, 4], 0), "epoch.inputs.return_to_base: expected true or false"),
    (
        "progress: visited unsorted",
        _pack(V, 3, 1, 0, 1, [0.0, 0.0, 0.0], None, [3, 2], [], False, 0, None),
        "progress.visited: ids must be strictly increasing",
    ),
    (
        "progress: position of 2",
        _pack(V, 3, 1, 0, 1, [0.0, 0.0], None, [], [], False, 0, None),
        "progress.position: expected a list of 3",
    ),
    (
        "progress: charge inf",
        _pack(V, 3, 1, 0, 1, [0.0, 0.0, 0.0], float("inf"), [], [], False, 0, None),
        "progress.charge_ah: expected a finite number",
    ),
    (
        "progress: leaving as int",
        _pack(V, 3, 1, 0, 1, [0.0, 0.0, 0.0], None, [], [], 1, 0, None),
        "progress.leaving: expected true or false",
    ),
    ("tasks: seq 0", _pack(V, 4, 0, []), "tasks.seq: expected an integer in 1.."),
    ("pose: missing velocity", _pack(V, 6, 1, 0, [0.0, 0.0, 0.0]), "pose: expected a list of 5"),
    ("pose: v1 body (no avoiding flag)", _pack(V, 6, 1, 0, [0.0] * 3, [0.0] * 3), "pose: expected a list of 5"),
    ("pose: avoiding as int", _pack(V, 6, 1, 0, [0.0] * 3, [0.0] * 3, 1), "pose.avoiding: expected true or false"),
    (
        "pose: negative time",
        _pack(V, 6, 1, -1, [0.0] * 3, [0.0] * 3, False),
        "pose.time_boot_ms: expected an integer >= 0, got -1",
    ),
    ("pose: NaN velocity", _pack(V, 6, 1, 0, [0.0] * 3, [0.0, float("nan"), 0.0], False), "pose.vel_enu_m_s[1]"),
    (
        "tasks: duplicate waypoint",
        _pack(V, 4, 1, [[1, 0.0, 0.0, 0.0], [1, 1.0, 0.0, 0.0]]),
        "tasks.waypoints: duplicate waypoint id",
    ),
    (
        "snapshot: state of another sender",
        _pack(V, 5, 3, msgpack.unpackb(GOOD_RECORD)[2:], _state_body(), [], None),
        "snapshot.state: sender 2 differs from the snapshot's 3",
    ),
]


@pytest.mark.parametrize(("payload", "message"), [(p, m) for _, p, m in MALFORMED], ids=[n for n, _, _ in MALFORMED])
def test_every_malformed_payload_is_rejected_with_one_clear_message(payload: bytes, message: str) -> None:
    with pytest.raises(BusProtocolError) as info:
        decode(payload)
    text = str(info.value)
    assert message in text, text
    assert "\n" not in text and len(text) < 400
    assert isinstance(info.value, RemoteProtocolError) and isinstance(info.value, ValueError)


def test_the_good_variants_of_the_malformed_table_decode() -> None:
    # The table's variants start from valid messages: make sure the base cases really are valid.
    assert isinstance(decode(_pack(V, 1, *_state_body())), GossipState)
    assert isinstance(decode(GOOD_RECORD), EpochRecord)
    assert isinstance(decode(_pack(V, 3, 1, 0, 1, [0.0, 0.0, 0.0], None, [2, 3], [], False, 0, None)), Progress)
    # Integral floats may arrive as integers from other encoders; they are accepted as floats.
    p = decode(_pack(V, 3, 1, 0, 1, [0, 0, 10], 2, [], [], False, 0, None))
    assert isinstance(p, Progress) and p.pos_enu_m == (0.0, 0.0, 10.0) and isinstance(p.charge_ah, float)


def test_oversized_payload_is_rejected_before_unpacking() -> None:
    with pytest.raises(BusProtocolError, match="exceeds"):
        decode(b"\x00" * (bus.MAX_PAYLOAD_BYTES + 1))
    with pytest.raises(BusProtocolError, match="expected bytes"):
        decode("text")  # type: ignore[arg-type]


@settings(max_examples=400, deadline=None)
@given(data=st.binary(max_size=300))
def test_random_bytes_never_raise_anything_but_bus_errors(data: bytes) -> None:
    with contextlib.suppress(BusProtocolError):
        decode(data)


@settings(max_examples=300, deadline=None)
@given(msg=messages, data=st.data())
def test_corrupted_payloads_decode_or_fail_cleanly(msg: bus.BusMessage, data: st.DataObject) -> None:
    payload = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(payload) - 1))
        payload[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(payload)))
    try:
        back = decode(bytes(payload[:cut]))
    except BusProtocolError:
        return
    assert encode(back)  # whatever decodes is a valid message again


@settings(max_examples=200, deadline=None)
@given(state=gossip_states(), other=gossip_states(), seq=st.integers(0, 1 << 40))
def test_a_state_without_its_seq_identifies_re_publishes(state: GossipState, other: GossipState, seq: int) -> None:
    again = replace(state, seq=seq)
    first, second = state_without_seq(encode(state)), state_without_seq(encode(again))
    assert first is not None and second is not None
    assert (first[0], second[0]) == (state.seq, seq)
    assert first[1] == second[1]  # only the seq differs
    third = state_without_seq(encode(other))
    assert third is not None
    assert (third[1] == first[1]) == (replace(other, seq=0) == replace(state, seq=0))


@settings(max_examples=200, deadline=None)
@given(msg=messages, data=st.binary(max_size=200))
def test_state_without_seq_is_none_for_anything_else(msg: bus.BusMessage, data: bytes) -> None:
    if not isinstance(msg, GossipState):
        assert state_without_seq(encode(msg)) is None
    split = state_without_seq(data)  # never raises
    if split is not None:
        assert split[0] >= 0 and len(split[1]) < len(data)


# ----------------------------------------------------------------------------------------------------
# Samples: key and payload together
# ----------------------------------------------------------------------------------------------------


def test_decode_sample_checks_topic_sender_and_mission() -> None:
    st_msg = decode(_pack(V, 1, *_state_body()))
    payload = encode(st_msg)
    assert decode_sample("m", "skybid/m/2/state", payload) == (2, st_msg)
    with pytest.raises(BusProtocolError, match="payload sender 2 differs from the key's node 3"):
        decode_sample("m", "skybid/m/3/state", payload)
    with pytest.raises(BusProtocolError, match="a state message on the progress topic"):
        decode_sample("m", "skybid/m/2/progress", payload)
    with pytest.raises(BusProtocolError, match="foreign mission"):
        decode_sample("other", "skybid/m/2/state", payload)
    with pytest.raises(BusProtocolError, match="carries no payload"):
        decode_sample("m", "skybid/m/2/alive", payload)
    announce = encode(TaskAnnounce(1, (Waypoint(3, (0.0, 0.0, 0.0)),)))
    assert decode_sample("m", "skybid/m/ground/tasks", announce)[0] == GROUND
    with pytest.raises(BusProtocolError, match="differs from the key's node 4"):
        decode_sample("m", "skybid/m/4/tasks", announce)
    with pytest.raises(BusProtocolError, match="the ground node only publishes tasks"):
        decode_sample("m", "skybid/m/ground/epoch", GOOD_RECORD)
    pose = encode(bus.Pose(4, 1200, (1.0, 2.0, 3.0), (0.0, 0.5, 0.0)))
    assert decode_sample("m", "skybid/m/4/pose", pose)[0] == 4
    with pytest.raises(BusProtocolError, match="differs from the key's node 5"):
        decode_sample("m", "skybid/m/5/pose", pose)
    # Records are relayed: any drone may publish any record.
    assert isinstance(decode_sample("m", "skybid/m/9/epoch", GOOD_RECORD)[1], EpochRecord)


def test_bus_module_is_a_pure_core() -> None:
    schema = sorted(p.name for p in (ROOT / "onboard" / "gossip").glob("bus*.py"))
    for name in [*schema, "consensus.py", "events.py", "membership.py", "timers.py"]:
        path = ROOT / "onboard" / "gossip" / name
        found = {u.what for u in uses(path.read_text(), f"onboard/gossip/{name}")}
        assert not {m for m in found if m.split(".")[0] in IO_MODULES or m == "print()"}, name
        assert not {m for m in found if m.split(".")[0] in ("bridge", "simvehicle")}, name
    assert AllocatorKind.AUCTION.value == "auction"
