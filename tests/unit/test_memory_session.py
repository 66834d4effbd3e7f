"""The in-process gossip mesh (`onboard.gossip.memory_session`): zenoh's key matching and delivery rules that the
gossip bus relies on, and `bridge.resultcompare`'s notion of "the same result"."""

from __future__ import annotations

import threading
from typing import Any

from bridge.resultcompare import differences
from onboard.gossip.memory_session import MemoryMesh, SampleKind, _chunks, _match


class Remote:  # zenoh.Locality.REMOTE as the bus passes it (matched by name)
    name = "REMOTE"


def test_key_expressions_match_as_in_zenoh() -> None:
    assert _match(_chunks("skybid/m/**"), _chunks("skybid/m/3/state"))
    assert _match(_chunks("skybid/m/*/alive"), _chunks("skybid/m/3/alive"))
    assert not _match(_chunks("skybid/m/*/alive"), _chunks("skybid/m/3/state"))
    assert not _match(_chunks("skybid/m/*/alive"), _chunks("skybid/other/3/alive"))
    assert _match(_chunks("a/**/c"), _chunks("a/c")) and _match(_chunks("a/**/c"), _chunks("a/b/b/c"))


def test_puts_reach_other_sessions_in_order_and_not_our_own_remote_only_subscriber() -> None:
    mesh = MemoryMesh()
    a, b = mesh.open(), mesh.open()
    got_a: list[tuple[str, bytes]] = []
    got_b: list[tuple[str, bytes]] = []
    a.declare_subscriber("skybid/m/**", lambda s: got_a.append((s.key_expr, s.payload.to_bytes())),
                         allowed_origin=Remote())
    b.declare_subscriber("skybid/m/**", lambda s: got_b.append((s.key_expr, s.payload.to_bytes())))
    pub = a.declare_publisher("skybid/m/1/pose")
    for k in range(3):
        pub.put(bytes([k]))
    b.put("skybid/x/2/pose", b"foreign")  # another mission: nobody here listens
    assert got_a == []
    assert got_b == [("skybid/m/1/pose", bytes([k])) for k in range(3)]
    assert pub.matching_status.matching is False  # no ground bridge in process: the MAVLink tap stays off


def test_liveliness_history_and_departure() -> None:
    mesh = MemoryMesh()
    a, b = mesh.open(), mesh.open()
    token = a.liveliness().declare_token("skybid/m/1/alive")
    seen: list[tuple[str, Any]] = []
    b.liveliness().declare_subscriber("skybid/m/*/alive", lambda s: seen.append((s.key_expr, s.kind)), history=True)
    assert seen == [("skybid/m/1/alive", SampleKind.PUT)]
    token.undeclare()
    a.liveliness().declare_token("skybid/m/1/alive")
    a.close()  # a closed session's tokens go too
    assert [k for _, k in seen] == [SampleKind.PUT, SampleKind.DELETE, SampleKind.PUT, SampleKind.DELETE]


def test_get_collects_replies_answered_from_another_thread() -> None:
    mesh = MemoryMesh()
    a, b, c = mesh.open(), mesh.open(), mesh.open()

    def answer_later(key: str) -> Any:
        def on_query(query: Any) -> None:
            def reply() -> None:
                query.reply(key, key.encode())
                query.drop()
            threading.Thread(target=reply).start()  # as the bus's worker thread answers
        return on_query

    a.declare_queryable("skybid/m/1/snapshot", answer_later("skybid/m/1/snapshot"))
    b.declare_queryable("skybid/m/2/snapshot", answer_later("skybid/m/2/snapshot"))
    replies = sorted(r.ok.key_expr for r in c.get("skybid/m/*/snapshot", timeout=5.0) if r.ok is not None)
    assert replies == ["skybid/m/1/snapshot", "skybid/m/2/snapshot"]


def test_get_gives_up_on_a_queryable_that_never_answers() -> None:
    mesh = MemoryMesh()
    a, c = mesh.open(), mesh.open()
    a.declare_queryable("skybid/m/1/snapshot", lambda q: None)
    assert list(c.get("skybid/m/*/snapshot", timeout=0.05)) == []


def test_results_compare_decisions_exactly_and_times_to_a_few_ticks() -> None:
    base = {"completed": True, "wall_time_s": 3.0, "real_time_factor": 22.0, "min_separation_m": 1.777,
            "drones": [{"id": 1, "visited": [1, 2], "returns": [{"at_s": 26.03, "reason": "battery"}],
                        "final_soc": 1.0, "min_soc": 0.1166}], "mavlink": {"1": {"frames_sent": 5}}}
    run_to_run = {**base, "wall_time_s": 2.0, "real_time_factor": 33.0, "min_separation_m": 1.7773,
                  "drones": [{"id": 1, "visited": [1, 2], "returns": [{"at_s": 26.02, "reason": "battery"}],
                              "final_soc": 0.31, "min_soc": 0.1165}], "mavlink": {"1": {"frames_sent": 9}}}
    assert differences(base, run_to_run) == []
    other_route = {**base, "drones": [{**base["drones"][0], "visited": [2, 1]}]}  # type: ignore[dict-item]
    assert differences(base, other_route) == [".drones[0].visited[0]: 1 vs 2", ".drones[0].visited[1]: 2 vs 1"]
    late = {**base, "drones": [{**base["drones"][0], "returns": [{"at_s": 27.0, "reason": "battery"}]}]}  # type: ignore[dict-item]
    assert len(differences(base, late)) == 1
    assert differences(base, {**base, "completed": False}) == [".completed: True vs False"]


def test_decoded_samples_are_shared_and_bad_ones_are_never_cached() -> None:
    import pytest

    from onboard.gossip import bus

    pose = bus.Pose(3, 1200, (1.0, 2.0, 3.0), (0.0, 0.5, 0.0), True)
    key = bus.key("m", 3, bus.Topic.POSE)
    payload = bus.encode(pose)
    first = bus.decode_sample("m", key, payload)
    assert first == (3, pose)
    assert bus.decode_sample("m", key, bytes(payload)) is first  # another receiver: the same decoded message
    for _ in range(2):  # a bad sample fails every time, for every receiver
        with pytest.raises(bus.BusProtocolError):
            bus.decode_sample("m", bus.key("m", 4, bus.Topic.POSE), payload)  # key and sender disagree
