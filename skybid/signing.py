"""MAVLink 2 signing keys on disk: 32 bytes, stored as 64 hex characters, readable by the owner only."""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path


class SigningKeyError(ValueError):
    """A key file that cannot be used."""


def load_key(path: Path) -> bytes:
    """Read a key file: 64 hex characters (whitespace ignored) or exactly 32 raw bytes."""
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise SigningKeyError(f"signing key {path}: cannot read: {err.strerror}") from None
    text = raw.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(raw) == 32:
        return raw
    raise SigningKeyError(f"signing key {path}: expected 64 hex characters or 32 raw bytes, got {len(raw)} bytes")


def write_key(path: Path, key: bytes | None = None) -> bytes:
    """Write a (new random) key with owner-only permissions and return it."""
    key = secrets.token_bytes(32) if key is None else key
    if len(key) != 32:
        raise SigningKeyError(f"a signing key is 32 bytes, got {len(key)}")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, stat.S_IRUSR | stat.S_IWUSR)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    os.chmod(path, stat.S_IRUSR | stat.S_IWUSR)
    return key


def write_run_keys(directory: Path, sysids: list[int]) -> dict[int, Path]:
    """A fresh random key per vehicle for one run, in an owner-only folder: ``{sysid: key file}``.

    The folder is created (or tightened) to mode 0700 and each file written 0600, so no other local user can
    read a key and command the vehicle.
    """
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, stat.S_IRWXU)
    out: dict[int, Path] = {}
    for sysid in sysids:
        path = directory / f"vehicle{sysid}.key"
        path.unlink(missing_ok=True)  # a key file from an earlier run may be read-only
        write_key(path)
        out[sysid] = path
    return out
