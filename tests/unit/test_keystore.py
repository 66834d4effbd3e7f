"""Names and manifest checks of the fleet keystore (`skybid.keystore`), without certificates."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from skybid.keystore import KeystoreError, drone_cn, ground_cn, load_fleet, manifest_doc, node_of_cn, parse_node


def test_names() -> None:
    assert drone_cn(7) == "drone7" and ground_cn("van-2") == "ground-van-2"
    assert node_of_cn("drone7") == 7 and node_of_cn("ground-base") == "ground"
    for cn in ("drone07", "drone0", "drone251", "router", "ground-", "ground-Base", "x"):
        assert node_of_cn(cn) is None, cn
    assert parse_node("3") == "drone3" and parse_node("router") == "router" and parse_node("ground-a") == "ground-a"
    for bad in (0, 251, True):
        with pytest.raises(KeystoreError):
            drone_cn(bad)
    for bad_name in ("", "Base", "-a", "a" * 40, "a/b"):
        with pytest.raises(KeystoreError):
            ground_cn(bad_name)
    with pytest.raises(KeystoreError):
        parse_node("drone07")


@pytest.mark.parametrize("change, message", [
    ({"format": 2}, "unsupported keystore format 2"),
    ({"generation": 0}, "generation must be"),
    ({"drones": [0]}, "a drone id"),
    ({"ground": ["A"]}, "a ground station name"),
    ({"revoked": [3]}, "revoked must be"),
    ({"endpoints": {"listen": [7447]}}, "endpoints must be"),
])
def test_bad_manifests_are_clear_errors(tmp_path: Path, change: dict[str, object], message: str) -> None:
    doc = manifest_doc(1, [1, 2], ["base"], [], {"listen": ["tls/0.0.0.0:7447"], "connect": [], "routers": []})
    (tmp_path / "ca").mkdir()
    (tmp_path / "ca" / "ca.pem").write_text("-----BEGIN CERTIFICATE-----\n")
    (tmp_path / "fleet.json").write_text(json.dumps(doc))
    assert load_fleet(tmp_path).members == ("drone1", "drone2", "ground-base")
    (tmp_path / "fleet.json").write_text(json.dumps(doc | change))
    with pytest.raises(KeystoreError, match=message):
        load_fleet(tmp_path)
