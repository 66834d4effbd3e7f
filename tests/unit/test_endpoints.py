"""Endpoint URLs: every scheme parses, and every bad string is an EndpointError that names it."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from skybid.endpoints import Endpoint, EndpointError, Scheme, parse_endpoint
from skybid.portsfile import resolve_ports_url


@pytest.mark.parametrize(("url", "expected"), [
    ("udpin://0.0.0.0:14550", Endpoint(Scheme.UDP_IN, "0.0.0.0", 14550)),
    ("udpout://127.0.0.1:14540", Endpoint(Scheme.UDP_OUT, "127.0.0.1", 14540)),
    ("tcp://localhost:5760", Endpoint(Scheme.TCP, "localhost", 5760)),
    ("tcpout://10.0.0.2:5762", Endpoint(Scheme.TCP, "10.0.0.2", 5762)),
    ("tcpin://127.0.0.1:5760", Endpoint(Scheme.TCP_IN, "127.0.0.1", 5760)),
    ("serial:///dev/ttyUSB0:57600", Endpoint(Scheme.SERIAL, device="/dev/ttyUSB0", baud=57600)),
    ("UDPIN://127.0.0.1:0", Endpoint(Scheme.UDP_IN, "127.0.0.1", 0)),
    ("udpin://:14550", Endpoint(Scheme.UDP_IN, "127.0.0.1", 14550)),  # defaults bind to loopback
    ("udpin://[::1]:14550", Endpoint(Scheme.UDP_IN, "::1", 14550)),
    ("udpout://host:65535", Endpoint(Scheme.UDP_OUT, "host", 65535)),
])
def test_every_scheme_parses(url: str, expected: Endpoint) -> None:
    assert parse_endpoint(url) == expected


def test_every_scheme_is_reachable() -> None:
    urls = ["udpin://h:1", "udpout://h:1", "tcp://h:1", "tcpin://h:1", "serial:///dev/x:9600"]
    assert {parse_endpoint(u).scheme for u in urls} == set(Scheme)


@pytest.mark.parametrize("url", [
    "",
    "14550",
    "127.0.0.1:14550",
    "udp://127.0.0.1:14540",  # MAVSDK's deprecated form means udpout for an address: refuse the ambiguity
    "http://127.0.0.1:80",
    "udpin://127.0.0.1",
    "udpin://127.0.0.1:",
    "udpin://127.0.0.1:port",
    "udpin://127.0.0.1:70000",
    "udpin://127.0.0.1:-1",
    "udpin://127.0.0.1:+14550",
    "udpin://127.0.0.1:14_550",
    "udpin://127.0.0.1: 14550",
    "udpin://127.0.0.1:14550/x",
    "serial://dev/ttyUSB0:57600",
    "serial:///dev/ttyUSB0",
    "serial:///dev/ttyUSB0:0",
])
def test_bad_strings_name_themselves(url: str) -> None:
    with pytest.raises(EndpointError) as err:
        parse_endpoint(url)
    assert repr(url) in str(err.value)
    assert isinstance(err.value, ValueError)


host = st.from_regex(r"[a-z0-9][a-z0-9.\-]{0,20}", fullmatch=True)


@given(st.sampled_from([Scheme.UDP_IN, Scheme.UDP_OUT, Scheme.TCP, Scheme.TCP_IN]), host, st.integers(0, 65535))
def test_url_round_trip(scheme: Scheme, h: str, port: int) -> None:
    e = Endpoint(scheme, h, port)
    assert parse_endpoint(e.url()) == e


@given(st.from_regex(r"/dev/[a-zA-Z0-9]{1,10}", fullmatch=True), st.integers(1, 4_000_000))
def test_serial_url_round_trip(device: str, baud: int) -> None:
    e = Endpoint(Scheme.SERIAL, device=device, baud=baud)
    assert parse_endpoint(e.url()) == e


async def test_a_ports_url_resolves_to_the_vehicle_entry_once_the_file_is_written(tmp_path: Path) -> None:
    ports = tmp_path / "ports.json"
    waiting = asyncio.create_task(resolve_ports_url(f"ports:{ports}", 2, timeout_s=30))
    await asyncio.sleep(0)  # let it look for the file before the world writes it
    assert not waiting.done()
    ports.write_text(json.dumps({"vehicles": [{"sysid": 1, "mavsdk_url": "udpout://127.0.0.1:4001"},
                                              {"sysid": 2, "mavsdk_url": "udpout://127.0.0.1:4002"}]}))
    assert await waiting == "udpout://127.0.0.1:4002"
    assert await resolve_ports_url("udpout://127.0.0.1:9", 2) == "udpout://127.0.0.1:9"


async def test_a_ports_url_fails_clearly(tmp_path: Path) -> None:
    ports = tmp_path / "ports.json"
    with pytest.raises(EndpointError, match="no ports file after"):
        await resolve_ports_url(f"ports:{ports}", 1, timeout_s=0.0)
    ports.write_text(json.dumps({"vehicles": [{"sysid": 1, "mavsdk_url": "udpout://127.0.0.1:4001"}]}))
    with pytest.raises(EndpointError, match="lists no vehicle 3"):
        await resolve_ports_url(f"ports:{ports}", 3)
    ports.write_text("{not json")
    with pytest.raises(EndpointError, match="unreadable ports file"):
        await resolve_ports_url(f"ports:{ports}", 1)
