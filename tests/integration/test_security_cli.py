"""`skybid fleet provision | rotate | revoke | show` and the `--fleet` options of `skybid onboard` / `skybid
bridge` on the command line: files, exit codes, clear errors."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from bridge.cli import main
from bridge.fleet_cli import parse_ids
from skybid.keystore import load_fleet

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]


def test_parse_ids() -> None:
    assert parse_ids("1..4") == [1, 2, 3, 4]
    assert parse_ids("1,3,7") == [1, 3, 7]
    assert parse_ids("1..3,7,2") == [1, 2, 3, 7]
    for bad in ("4..1", "a", "1..", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_ids(bad)


def test_fleet_provision_rotate_revoke_show(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ks = tmp_path / "ks"
    assert main(["fleet", "provision", str(ks), "--drones", "1..3", "--ground", "base", "--ground", "van",
                 "--connect", "tls/10.0.0.1:7447", "--router", "tls/10.0.0.2:7447"]) == 0
    fleet = load_fleet(ks)
    assert fleet.members == ("drone1", "drone2", "drone3", "ground-base", "ground-van")
    assert fleet.connect == ("tls/10.0.0.1:7447",)
    assert (fleet.node_dir("drone2") / "zenoh-client.json5").is_file()
    assert ks.stat().st_mode & 0o077 == 0
    assert main(["fleet", "provision", str(ks), "--drones", "1"]) == 2
    assert "already holds" in capsys.readouterr().err
    before = fleet.node("drone2").cert.read_bytes()
    assert main(["fleet", "rotate", str(ks), "2", "--signing-key"]) == 0
    assert fleet.node("drone2").cert.read_bytes() != before
    assert main(["fleet", "revoke", str(ks), "ground-van"]) == 0
    fleet = load_fleet(ks)
    assert fleet.generation == 2 and fleet.revoked == ("ground-van",) and fleet.ground == ("base",)
    peer = json.loads((fleet.node_dir("drone1") / "zenoh-peer.json5").read_text())
    assert peer["connect"]["endpoints"] == ["tls/10.0.0.1:7447"]  # the provisioning options survive a revoke
    names = [cn for s in peer["access_control"]["subjects"] for cn in s["cert_common_names"]]
    assert "ground-van" not in names
    capsys.readouterr()
    assert main(["fleet", "show", str(ks)]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["generation"] == 2 and set(shown["nodes"]) == {"drone1", "drone2", "drone3", "ground-base", "router"}
    assert main(["fleet", "revoke", str(ks), "drone7"]) == 2
    assert "not a node" in capsys.readouterr().err


def test_onboard_and_bridge_refuse_a_bad_fleet_option(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ks = tmp_path / "ks"
    assert main(["fleet", "provision", str(ks), "--drones", "1,2", "--ground", "a", "--ground", "b"]) == 0
    capsys.readouterr()
    vehicle = ["--vehicle", "udpout://127.0.0.1:9", "--scenario", "paper-multi"]
    assert main(["onboard", "--fleet", str(ks), "--id", "5", *vehicle]) == 2
    assert "drone5 is not a node" in capsys.readouterr().err
    assert main(["onboard", "--fleet", str(ks), "--id", "1", "--zenoh", str(tmp_path / "z.json5"), *vehicle]) == 2
    assert "--fleet and --zenoh" in capsys.readouterr().err
    assert main(["bridge", "--mission", "m", "--fleet", str(ks), "--gcs", "udpin://127.0.0.1:0"]) == 2
    assert "pick one with --ground-name" in capsys.readouterr().err
    (ks / "nodes" / "ground-a" / "key.pem").chmod(0o640)
    assert main(["bridge", "--mission", "m", "--fleet", str(ks), "--ground-name", "a",
                 "--gcs", "udpin://127.0.0.1:0"]) == 2
    assert "readable by others" in capsys.readouterr().err
    assert main(["onboard", "--fleet", str(tmp_path), "--id", "1", *vehicle]) == 2
    assert "not a fleet keystore" in capsys.readouterr().err


def test_status_shows_the_bridges_refused_links(tmp_path: Path) -> None:
    from bridge.status import bridge_commands, render_bridge

    path = tmp_path / "bridge_stats.json"
    path.write_text(json.dumps({"gcs": {}, "mesh": {"refused_links": 3, "up_samples": 7}}))
    links = bridge_commands(path)
    assert links == {"zenoh: links refused (not fleet members)": {"refused_links": 3}}
    assert render_bridge(links).splitlines()[1].split()[-1] == "3"


def test_run_with_a_keystore_that_lacks_a_drone_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ks = tmp_path / "ks"
    assert main(["fleet", "provision", str(ks), "--drones", "1", "--ground", "base"]) == 0
    assert main(["run", "paper-multi", "--fleet", str(ks), "--out", str(tmp_path / "run"), "--quiet"]) == 2
    assert "drone2 is not a node" in capsys.readouterr().err
