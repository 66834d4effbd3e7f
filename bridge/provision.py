"""``skybid fleet provision | rotate | revoke``: make and maintain a fleet keystore (layout: `skybid.keystore`).

Certificates are made with the `cryptography` package: ECDSA P-256 keys, SHA-256 signatures, a self-signed
CA (path length 0) and one leaf per node with its common name, a SAN of the same name and both TLS usages
(a peer is the server of the links it accepts and the client of the ones it dials). Private files are
written owner-only (0600) in owner-only folders (0700).

Revocation: zenoh checks no revocation list, so a revoked certificate must stop verifying. ``revoke``
therefore re-issues the CA (``generation`` + 1) and re-signs every remaining node's *existing* key with it:
each node needs its new ``cert.pem`` and ``ca/ca.pem`` (not a new key), and the revoked node's certificate,
signed by the old CA, fails the TLS handshake everywhere. ``--keep-ca`` only takes the name out of the
ACL (the node still gets a link, on which nothing passes): cheaper to deploy, weaker (docs/security.md).
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
import stat
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from skybid.keystore import (
    MANIFEST,
    ROUTER_CN,
    Fleet,
    KeystoreError,
    drone_cn,
    ground_cn,
    load_fleet,
    manifest_doc,
)
from skybid.signing import write_key

CA_DAYS = 3650
NODE_DAYS = 365
_BACKDATE = datetime.timedelta(minutes=5)  # tolerate clocks a little behind the provisioning machine's
_ORG = "skybid fleet"
DEFAULT_LISTEN = "tls/0.0.0.0:7447"


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


def _write_private(path: Path, data: bytes) -> None:
    """Owner-only file, replaced atomically (a reader never sees a half-written key)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, stat.S_IRUSR | stat.S_IWUSR)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    tmp.replace(path)


def _write_public(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.chmod(tmp, 0o644)
    tmp.replace(path)


def _private_dir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, stat.S_IRWXU)
    return path


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, _ORG), x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _make_ca(generation: int, days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(f"skybid fleet CA (generation {generation})")
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - _BACKDATE).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def _issue(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate, cn: str,
           public_key: ec.EllipticCurvePublicKey, days: int) -> x509.Certificate:
    now = _now()
    not_after = min(now + datetime.timedelta(days=days), ca_cert.not_valid_after_utc)
    return (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_cert.subject).public_key(public_key)
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - _BACKDATE).not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=True, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(cn)]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))


def _load_ca(fleet: Fleet) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    if not fleet.ca_key.is_file():
        raise KeystoreError(f"{fleet.ca_key}: the CA's key is needed (run this on the provisioning machine)")
    key = serialization.load_pem_private_key(fleet.ca_key.read_bytes(), password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise KeystoreError(f"{fleet.ca_key}: not an EC key")
    return key, x509.load_pem_x509_certificate(fleet.ca_cert.read_bytes())


def _write_ca(root: Path, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
    d = _private_dir(root / "ca")
    _write_private(d / "ca.key", _key_pem(key))
    _write_public(d / "ca.pem", _cert_pem(cert))


def _new_node(fleet_root: Path, cn: str, ca: tuple[ec.EllipticCurvePrivateKey, x509.Certificate], days: int) -> None:
    d = _private_dir(fleet_root / (ROUTER_CN if cn == ROUTER_CN else f"nodes/{cn}"))
    key = ec.generate_private_key(ec.SECP256R1())
    _write_private(d / "key.pem", _key_pem(key))
    _write_public(d / "cert.pem", _cert_pem(_issue(*ca, cn, key.public_key(), days)))


def _resign_node(fleet: Fleet, cn: str, ca: tuple[ec.EllipticCurvePrivateKey, x509.Certificate], days: int) -> None:
    d = fleet.node_dir(cn)
    key = serialization.load_pem_private_key((d / "key.pem").read_bytes(), password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise KeystoreError(f"{d / 'key.pem'}: not an EC key")
    _write_public(d / "cert.pem", _cert_pem(_issue(*ca, cn, key.public_key(), days)))


def _write_manifest(root: Path, generation: int, drones: Sequence[int], ground: Sequence[str],
                    revoked: Sequence[str], listen: Sequence[str], connect: Sequence[str],
                    routers: Sequence[str]) -> Fleet:
    doc = manifest_doc(generation, list(drones), list(ground), list(revoked),
                       {"listen": list(listen), "connect": list(connect), "routers": list(routers)})
    _write_public(root / MANIFEST, (json.dumps(doc, indent=2) + "\n").encode())
    return load_fleet(root)


def write_node_configs(fleet: Fleet) -> None:
    """Every node's ``zenoh-peer.json5`` (and ``zenoh-client.json5`` when ``routers`` are given) and the router's
    ``zenoh-router.json5``, with the manifest's endpoints and absolute paths into this keystore (for zenohd and
    tools other than skybid, which builds the same configs from the keystore itself)."""
    from onboard.gossip.zenoh_tls import secure_client_config, secure_peer_config, secure_router_config

    def dump(path: Path, cfg: dict[str, Any]) -> None:
        _write_public(path, (json.dumps(cfg, indent=2) + "\n").encode())

    listen, connect, routers = fleet.listen, fleet.connect, fleet.routers
    for cn in fleet.members:
        d = fleet.node_dir(cn)
        dump(d / "zenoh-peer.json5", secure_peer_config(fleet, cn, listen=list(listen), connect=list(connect)))
        if routers:
            dump(d / "zenoh-client.json5", secure_client_config(fleet, cn, routers=list(routers)))
        else:
            (d / "zenoh-client.json5").unlink(missing_ok=True)
    dump(fleet.node_dir(ROUTER_CN) / "zenoh-router.json5",
         secure_router_config(fleet, listen=list(routers) or [DEFAULT_LISTEN]))


def provision(root: str | Path, drones: Sequence[int], ground: Sequence[str] = (), *, node_days: int = NODE_DAYS,
              ca_days: int = CA_DAYS, listen: Sequence[str] = (DEFAULT_LISTEN,), connect: Sequence[str] = (),
              routers: Sequence[str] = ()) -> Fleet:
    """A new keystore in ``root`` (which must not hold one): CA, every node, the router, signing keys, configs."""
    base = Path(root)
    if (base / MANIFEST).exists():
        raise KeystoreError(f"{base} already holds a fleet keystore (use rotate / revoke, or a new folder)")
    if not drones:
        raise KeystoreError("a fleet needs at least one drone (--drones 1..N)")
    if len(set(drones)) != len(drones) or len(set(ground)) != len(ground):
        raise KeystoreError("drone ids and ground station names must be unique")
    cns = [drone_cn(d) for d in drones] + [ground_cn(g) for g in ground]  # validates the names
    if node_days < 1 or ca_days < node_days:
        raise KeystoreError(f"validity: need 1 <= node days <= CA days, got {node_days} and {ca_days}")
    _private_dir(base)
    ca = _make_ca(1, ca_days)
    _write_ca(base, *ca)
    for cn in [*cns, ROUTER_CN]:
        _new_node(base, cn, ca, node_days)
    signing = _private_dir(base / "signing")
    for d in drones:
        write_key(signing / f"vehicle{d}.key")
    write_key(signing / "fleet.key")
    fleet = _write_manifest(base, 1, drones, ground, [], listen, connect, routers)
    write_node_configs(fleet)
    return fleet


def rotate(root: str | Path, cn: str, *, node_days: int = NODE_DAYS, signing: bool = False) -> Fleet:
    """A new key and certificate for one node under the current CA (``signing``: a drone's MAVLink key too).

    The node's old certificate keeps verifying until it expires: for a key that may be compromised, revoke the
    node instead (that re-issues the CA)."""
    fleet = load_fleet(root)
    fleet.node(cn)  # a member (or the router)
    _new_node(fleet.root, cn, _load_ca(fleet), node_days)
    if signing:
        if not cn.startswith("drone"):
            raise KeystoreError(f"{cn}: only drones have a vehicle signing key")
        write_key(fleet.root / "signing" / f"vehicle{int(cn[5:])}.key")
    return fleet


def revoke(root: str | Path, cn: str, *, keep_ca: bool = False, node_days: int = NODE_DAYS,
           ca_days: int = CA_DAYS) -> Fleet:
    """Take node ``cn`` out of the fleet; by default re-issue the CA and re-sign everyone else (module notes)."""
    fleet = load_fleet(root)
    if cn == ROUTER_CN:
        raise KeystoreError("the router cannot be revoked; rotate it, or re-provision")
    fleet.node(cn)
    drones = [d for d in fleet.drones if drone_cn(d) != cn]
    ground = [g for g in fleet.ground if ground_cn(g) != cn]
    if not drones:
        raise KeystoreError(f"revoking {cn} would leave the fleet without a drone")
    generation = fleet.generation
    if not keep_ca:
        _load_ca(fleet)  # only on the provisioning machine
        generation += 1
        ca = _make_ca(generation, ca_days)
        _write_ca(fleet.root, *ca)
        for other in [*(drone_cn(d) for d in drones), *(ground_cn(g) for g in ground), ROUTER_CN]:
            _resign_node(fleet, other, ca, node_days)
    gone = fleet.node_dir(cn)
    revoked_dir = _private_dir(fleet.root / "revoked")
    target = revoked_dir / f"{cn}-g{fleet.generation}"
    shutil.rmtree(target, ignore_errors=True)
    gone.replace(target)  # kept for the record (and the tests' adversary); never deployed again
    if cn.startswith("drone"):
        (fleet.root / "signing" / f"vehicle{int(cn[5:])}.key").unlink(missing_ok=True)
    new = _write_manifest(fleet.root, generation, drones, ground, sorted({*fleet.revoked, cn}), fleet.listen,
                          fleet.connect, fleet.routers)
    write_node_configs(new)
    return new


def describe(root: str | Path) -> dict[str, Any]:
    """The manifest plus each certificate's expiry (``skybid fleet show``)."""
    fleet = load_fleet(root)

    def expiry(path: Path) -> str:
        return x509.load_pem_x509_certificate(path.read_bytes()).not_valid_after_utc.isoformat()

    return {"root": str(fleet.root), "generation": fleet.generation, "drones": list(fleet.drones),
            "ground": list(fleet.ground), "revoked": list(fleet.revoked), "ca_expires": expiry(fleet.ca_cert),
            "nodes": {cn: expiry(fleet.node_dir(cn) / "cert.pem") for cn in (*fleet.members, ROUTER_CN)
                      if (fleet.node_dir(cn) / "cert.pem").is_file()}}


def issue_outside(root: str | Path, cn: str, out_dir: Path, *, node_days: int = NODE_DAYS) -> Path:
    """A key and a certificate of the fleet's CA for ``cn`` in ``out_dir``, *without* adding ``cn`` to the fleet:
    a node staged before it joins (or a test's stranger). It opens TLS links, on which the fleet's access
    control lets nothing pass, and every member counts it as a refused link."""
    fleet = load_fleet(root)
    if cn in fleet.members:
        raise KeystoreError(f"{cn} is a member of the fleet already")
    _private_dir(out_dir)
    key = ec.generate_private_key(ec.SECP256R1())
    _write_private(out_dir / "key.pem", _key_pem(key))
    _write_public(out_dir / "cert.pem", _cert_pem(_issue(*_load_ca(fleet), cn, key.public_key(), node_days)))
    return out_dir


def run_keystore(drone_ids: Sequence[int], root: Path, given: Path | None) -> Fleet:
    """`skybid run --secure`: a fresh keystore for the run's drones and its ground bridge (CN ground-bridge) in
    ``root``, or the keystore ``given`` (``--fleet DIR``), which must hold every drone (and a ground station if the
    run starts a bridge; the first one is used). Errors are `skybid.scenario.ScenarioError` (the run's own)."""
    from skybid.scenario import ScenarioError

    if given is not None:
        try:
            fleet = load_fleet(given)
            for d in drone_ids:
                fleet.node(drone_cn(d))
                fleet.vehicle_key(d)
        except KeystoreError as err:
            raise ScenarioError(f"--fleet {given}: {err}") from None
        return fleet
    if root.exists():  # a reused --out folder: never fly with an earlier run's keys
        shutil.rmtree(root)
    # Nodes started by hand against this run (skybid status --fleet) listen on a free loopback port.
    return provision(root, drone_ids, ["bridge"], listen=["tls/127.0.0.1:0"])
