"""The real-log fixtures in ../shared/data (see its NOTICE.md), each named, never indexed from a glob.

Tests reach them through ``fixture(name)``, which skips with a clear message when a file is absent, so
adding a file to the shared folder never changes which file a test checks.
"""

from __future__ import annotations

from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
_NU = "sd_nuscenes_v1.0-mini_scene-{}.pkl"

# name -> (importer, path relative to DATA)
FIXTURES = {
    "av2-sensor-adcf7d18": ("av2", "av2/sensor_log_adcf7d18"),
    "av2-sensor-7fab2350": ("av2", "extra/av2/sensor_log_7fab2350"),
    "av2-forecasting-0a1e6f0a": ("av2", "av2/forecasting_0a1e6f0a"),
    "nuscenes-0553": ("scenarionet", "scenarionet/" + _NU.format("0553")),
    "nuscenes-1100": ("scenarionet", "scenarionet/" + _NU.format("1100")),
    "nuscenes-0061": ("scenarionet", "extra/scenarionet/" + _NU.format("0061")),
    "nuscenes-0103": ("scenarionet", "extra/scenarionet/" + _NU.format("0103")),
    "nuscenes-0757": ("scenarionet", "extra/scenarionet/" + _NU.format("0757")),
    "nuscenes-0796": ("scenarionet", "extra/scenarionet/" + _NU.format("0796")),
}
NUSCENES = sorted(k for k in FIXTURES if k.startswith("nuscenes"))


def fixture(name: str) -> Path:
    path = DATA / FIXTURES[name][1]
    if not path.exists():
        pytest.skip(f"real-data fixture {path} is absent (see ../shared/data/NOTICE.md)")
    return path


def import_fixture(name: str):
    from core.importers import import_av2, import_scenarionet

    return (import_av2 if FIXTURES[name][0] == "av2" else import_scenarionet)(fixture(name))
