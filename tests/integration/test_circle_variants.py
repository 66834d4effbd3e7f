"""S1/S2 beyond the shipped geometry: generated variants (bridge/circle_variants.py) flown end to end by
`skybid run` in lockstep on skybid's own vehicle must meet the issue's targets (a few seeds here; the sweep
is bench/bench_circle_variants.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from bridge.circle_variants import misses, scenario_toml, variant
from bridge.control_targets import read_certificates
from bridge.launcher import RunRequest, run
from bridge.resultcheck import inconsistencies
from skybid.scenario import ControllerKind

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


@pytest.mark.parametrize(("seed", "with_obstacle"), [(2, False), (0, True), (6, True)])
async def test_circle_variant_meets_targets(tmp_path: Path, seed: int, with_obstacle: bool) -> None:
    v = variant(seed, with_obstacle)
    path = tmp_path / f"{v.name}.toml"
    path.write_text(scenario_toml(v))
    result = await run(RunRequest(str(path), ControllerKind.CLBF, out_dir=tmp_path / "run", quiet=True))
    assert inconsistencies(result) == []
    cert = read_certificates(tmp_path / "run" / "drone1" / "certificates.csv")
    assert misses(v, result, cert.times_s, cert.errors_m) == [], (v, result)
