"""``ports:FILE`` vehicle URLs (adapter: waits on the file system): a drone started before its simulated vehicle
takes the URL that ``skybid sim --ports-file FILE`` writes for its sysid."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

from skybid.endpoints import EndpointError

PORTS_PREFIX = "ports:"  # ``ports:/run/dir/ports.json``: the URL a simulator's ports file gives this sysid


async def resolve_ports_url(url: str, sysid: int, timeout_s: float = 60.0) -> str:
    """``ports:FILE`` -> the MAVLink URL ``skybid sim --ports-file FILE`` lists for ``sysid`` (waiting, bounded,
    for the simulator to write it: a launcher can start the drones while the world is still starting up).
    Any other URL is returned unchanged."""
    if not url.startswith(PORTS_PREFIX):
        return url
    path = Path(url[len(PORTS_PREFIX):])
    deadline = time.monotonic() + timeout_s
    while not path.exists():  # written atomically (rename), so existing means complete
        if time.monotonic() > deadline:
            raise EndpointError(f"{url}: no ports file after {timeout_s:g} s (is the simulator running?)")
        await asyncio.sleep(0.01)
    try:
        vehicles = json.loads(path.read_text())["vehicles"]
        return next(str(v["mavsdk_url"]) for v in vehicles if v["sysid"] == sysid)
    except StopIteration:
        raise EndpointError(f"{url}: the ports file lists no vehicle {sysid}") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise EndpointError(f"{url}: unreadable ports file ({err})") from None
