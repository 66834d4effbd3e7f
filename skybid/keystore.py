"""The fleet keystore on disk: layout, names and loading (no cryptography here; `bridge.provision` writes it).

One directory per fleet, made by ``skybid fleet provision`` (the anchor is SROS2's keystore)::

    fleet.json                  the manifest: format, generation, drones, ground stations, revoked names
    ca/ca.pem                   the fleet CA's certificate (every node trusts only this CA)
    ca/ca.key                   the CA's private key (0600; keep it on the provisioning machine only)
    nodes/<CN>/cert.pem         a node's certificate, CN ``drone<ID>`` or ``ground-<NAME>``
    nodes/<CN>/key.pem          its private key (0600)
    nodes/<CN>/zenoh-peer.json5 its peer-mesh config (mTLS on every link, the fleet ACL), for zenohd & co.
    nodes/<CN>/zenoh-client.json5  the same node as a client of the fleet router
    router/...                  the fleet router's certificate, key and zenoh-router.json5
    signing/vehicle<ID>.key     MAVLink 2 signing key of drone ID's vehicle (0600)
    signing/fleet.key           the ground bridge's fleet system key (sysid 251; 0600)

The zenoh access-control list is built from the manifest wherever a config is made
(`onboard.gossip.zenoh_tls.fleet_cert_acl`), so it always matches ``fleet.json``.

A node deployed in the field needs ``fleet.json``, ``ca/ca.pem``, its own ``nodes/<CN>/`` and
its signing key(s) (a ground station: every vehicle's, to sign its commands); never ``ca/ca.key``.
Private files are owner-only; `load_fleet` refuses a keystore whose private files others can read.
"""

from __future__ import annotations

import json
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "FORMAT",
    "GROUND_PREFIX",
    "ROUTER_CN",
    "Fleet",
    "KeystoreError",
    "NodeFiles",
    "drone_cn",
    "ground_cn",
    "load_fleet",
    "node_of_cn",
    "parse_node",
]

FORMAT = 1
MANIFEST = "fleet.json"
GROUND_PREFIX = "ground-"
ROUTER_CN = "router"
FLEET_SYSID = 251  # the ground bridge's fleet system (`skybid bridge --sysid` default)
_GROUND_NAME = re.compile(r"[a-z0-9][a-z0-9-]{0,30}")
_MAX_DRONE_ID = 250  # a MAVLink sysid below the ground's (251 is the bridge's fleet system)


class KeystoreError(ValueError):
    """A keystore that cannot be used (missing file, bad manifest, private file readable by others)."""


def drone_cn(drone_id: int) -> str:
    """The certificate common name of a drone: ``drone<ID>``."""
    if isinstance(drone_id, bool) or not isinstance(drone_id, int) or not 1 <= drone_id <= _MAX_DRONE_ID:
        raise KeystoreError(f"a drone id is a MAVLink sysid 1..{_MAX_DRONE_ID}, got {drone_id!r}")
    return f"drone{drone_id}"


def ground_cn(name: str) -> str:
    """The certificate common name of a ground station: ``ground-<NAME>``."""
    if not isinstance(name, str) or not _GROUND_NAME.fullmatch(name):
        raise KeystoreError(f"a ground station name is 1-31 of a-z 0-9 - (starting with a letter or digit), "
                            f"got {name!r}")
    return GROUND_PREFIX + name


def node_of_cn(cn: str) -> int | str | None:
    """The bus node a common name speaks for: a drone id, ``"ground"`` for any ground station, None otherwise."""
    if cn.startswith(GROUND_PREFIX) and _GROUND_NAME.fullmatch(cn[len(GROUND_PREFIX):]):
        return "ground"
    if cn.startswith("drone") and cn[5:].isdigit() and str(int(cn[5:])) == cn[5:]:
        drone = int(cn[5:])
        return drone if 1 <= drone <= _MAX_DRONE_ID else None
    return None


def parse_node(text: str) -> str:
    """A node named on the command line (``3``, ``drone3``, ``ground-base``, ``router``) → its common name."""
    if text.isdigit():
        return drone_cn(int(text))
    if text == ROUTER_CN or node_of_cn(text) is not None:
        return text
    raise KeystoreError(f"{text!r}: expected a drone id, drone<ID>, ground-<NAME> or {ROUTER_CN}")


@dataclass(frozen=True, slots=True)
class NodeFiles:
    """One node's certificate and private key."""

    cn: str
    cert: Path
    key: Path


@dataclass(frozen=True, slots=True)
class Fleet:
    """A loaded keystore: the manifest plus paths (the files are read by zenoh and the MAVLink codec)."""

    root: Path
    generation: int  # bumped whenever the CA is re-issued (revoke): older certificates no longer verify
    drones: tuple[int, ...]
    ground: tuple[str, ...]  # ground station names (CN ground-<NAME>)
    revoked: tuple[str, ...]  # common names taken out of the fleet
    listen: tuple[str, ...] = ("tls/0.0.0.0:7447",)  # endpoints of the written node configs (provisioning options)
    connect: tuple[str, ...] = ()
    routers: tuple[str, ...] = ()

    @property
    def ca_cert(self) -> Path:
        return self.root / "ca" / "ca.pem"

    @property
    def ca_key(self) -> Path:
        return self.root / "ca" / "ca.key"

    @property
    def members(self) -> tuple[str, ...]:
        """Every node's common name (drones, then ground stations)."""
        return tuple(drone_cn(d) for d in self.drones) + tuple(ground_cn(g) for g in self.ground)

    def node_dir(self, cn: str) -> Path:
        return self.root / (ROUTER_CN if cn == ROUTER_CN else f"nodes/{cn}")

    def node(self, cn: str) -> NodeFiles:
        """The files of member ``cn`` (or the router); a revoked or unknown name is an error."""
        if cn in self.revoked:
            raise KeystoreError(f"{cn} was revoked from the fleet in {self.root}")
        if cn != ROUTER_CN and cn not in self.members:
            raise KeystoreError(f"{cn} is not a node of the fleet in {self.root} (members: {', '.join(self.members)})")
        d = self.node_dir(cn)
        files = NodeFiles(cn, d / "cert.pem", d / "key.pem")
        for path in (files.cert, files.key):
            if not path.is_file():
                raise KeystoreError(f"{cn}: missing {path}")
        _check_private(files.key)
        return files

    def vehicle_key(self, drone_id: int) -> Path:
        """The MAVLink 2 signing key of drone ``drone_id``'s vehicle."""
        return self._private(self.root / "signing" / f"vehicle{drone_id}.key")

    def fleet_key(self) -> Path:
        """The key of the ground bridge's fleet system (sysid 251): what ground stations sign commands to it with."""
        return self._private(self.root / "signing" / "fleet.key")

    def signing_keys(self) -> dict[int, Path]:
        """Every signing key present, ``{sysid: file}`` (the fleet system's under 251); a drone's deployed
        keystore holds only its own."""
        out: dict[int, Path] = {}
        for sysid, path in [*((d, self.root / "signing" / f"vehicle{d}.key") for d in self.drones),
                            (FLEET_SYSID, self.root / "signing" / "fleet.key")]:
            if path.is_file():
                out[sysid] = self._private(path)
        return out

    @staticmethod
    def _private(path: Path) -> Path:
        if not path.is_file():
            raise KeystoreError(f"missing {path}")
        _check_private(path)
        return path


def _check_private(path: Path) -> None:
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeystoreError(f"{path} is readable by others (mode {stat.S_IMODE(mode):04o}); chmod 600 it")


def manifest_doc(generation: int, drones: list[int], ground: list[str], revoked: list[str],
                 endpoints: dict[str, list[str]]) -> dict[str, Any]:
    """The manifest as written to ``fleet.json`` (``endpoints``: listen/connect/routers of the node configs)."""
    return {"format": FORMAT, "generation": generation, "drones": sorted(drones), "ground": sorted(ground),
            "revoked": sorted(revoked), "endpoints": endpoints}


def load_fleet(root: str | Path) -> Fleet:
    """Read and check a keystore's manifest and CA certificate (node files are checked by `Fleet.node`)."""
    base = Path(root)
    path = base / MANIFEST
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise KeystoreError(f"{base}: not a fleet keystore (no {MANIFEST}; make one with skybid fleet provision)"
                            ) from None
    except (OSError, ValueError) as err:
        raise KeystoreError(f"{path}: {err}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else doc
        raise KeystoreError(f"{path}: unsupported keystore format {found!r} (this build reads {FORMAT})")
    try:
        generation = doc["generation"]
        drones = tuple(doc["drones"])
        ground = tuple(doc["ground"])
        revoked = tuple(doc["revoked"])
        if isinstance(generation, bool) or not isinstance(generation, int) or generation < 1:
            raise KeystoreError(f"generation must be an integer >= 1, got {generation!r}")
        for d in drones:
            drone_cn(d)
        for g in ground:
            ground_cn(g)
        if not all(isinstance(r, str) for r in revoked):
            raise KeystoreError("revoked must be a list of common names")
        endpoints = doc.get("endpoints", {})
        lists = {k: tuple(endpoints.get(k, ())) for k in ("listen", "connect", "routers")}
        if not all(isinstance(e, str) for v in lists.values() for e in v):
            raise KeystoreError("endpoints must be lists of locators")
    except (KeyError, TypeError) as err:
        raise KeystoreError(f"{path}: bad manifest: {err}") from None
    except KeystoreError as err:
        raise KeystoreError(f"{path}: {err}") from None
    fleet = Fleet(base.resolve(), generation, drones, ground, revoked, lists["listen"] or ("tls/0.0.0.0:7447",),
                  lists["connect"], lists["routers"])
    if not fleet.ca_cert.is_file():
        raise KeystoreError(f"{base}: missing the CA certificate {fleet.ca_cert}")
    return fleet
