"""``railfbg run --check`` loads everything ``run`` would and names every problem: a DBC without
the named message, a missing calibration, source, secret or model file, an unknown source
scheme, a detector column the calibration does not have."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from railfbg.cli import main

ROOT = Path(__file__).resolve().parents[1]
FIX = ROOT / "fixtures"


def _config(tmp: Path, body: str) -> Path:
    p = tmp / "edge.toml"
    p.write_text('fleet = "f"\nvehicle = "car-1"\n' + body)
    return p


@pytest.fixture
def parts(tmp_path: Path) -> Path:
    for name in ("ingest-calibration.json", "ingest-small.rfbg"):
        shutil.copy(FIX / name, tmp_path / name)
    shutil.copy(FIX / "j1939" / "vector-j1939-excerpt.dbc", tmp_path / "truck.dbc")
    (tmp_path / "car.key").write_text("00112233445566778899aabbccddeeff\n")
    return tmp_path


GOOD = """
[interrogator]
source = "ingest-small.rfbg"
calibration = "ingest-calibration.json"
[detector]
right_column = 5
[vehicle_can]
interface = "virtual"
channel = "bench"
dbc = "truck.dbc"                   # relative to this file, like every other path
[alerts]
outbox = "outbox.sqlite"
secret_file = "car.key"
[alerts.link]
mode = "client"
connect = ["tcp/127.0.0.1:7447"]
"""


def test_a_good_config_is_ok_and_says_what_it_loaded(
    parts: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["run", str(_config(parts, GOOD)), "--check"]) == 0
    out = capsys.readouterr().out
    assert out.rstrip().endswith("edge.toml: ok")
    assert "calibration " in out and "2 sensor sets" in out
    assert "vehicle speed: CCVS.WheelBasedVehicleSpeed (SPN 84 attribute)" in out
    assert "read as 5 m per bit" in out  # the DBC's unit slip, named
    assert "zenoh mode client, connect tcp/127.0.0.1:7447, listen -" in out


def test_every_problem_is_named(parts: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = (
        GOOD.replace('"ingest-small.rfbg"', '"gone.rfbg"')
        .replace("right_column = 5", 'right_column = 99\nmodel = "nomodel.npz"')
        .replace('interface = "virtual"', 'interface = "virtual"\nspeed_message = "CCVS1"')
        .replace('secret_file = "car.key"', 'secret_file = "lost.key"')
        .replace('outbox = "outbox.sqlite"', 'outbox = "nodir/outbox.sqlite"')
    )
    assert main(["run", str(_config(parts, bad)), "--check"]) == 1
    err = capsys.readouterr().err.splitlines()
    where = str(parts / "edge.toml")
    problems = [ln for ln in err if ln.startswith(where)]
    text = "\n".join(problems)
    assert len(problems) == 6, text
    assert "detector.right_column = 99, but the calibration gives 6 acceleration columns" in text
    assert "detector.model:" in text and "nomodel.npz" in text
    assert "interrogator.source:" in text and "gone.rfbg" in text
    assert "alerts.outbox: folder" in text and "nodir does not exist" in text
    assert "alerts.secret_file:" in text and "lost.key" in text
    assert "vehicle_can:" in text and "no message 'CCVS1' (vehicle_can.speed_message)" in text
    assert err[-1] == f"railfbg run: {where}: 6 problem(s), see above"


def test_a_missing_calibration_and_an_unknown_source_scheme(
    parts: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    nocal = GOOD.replace('calibration = "ingest-calibration.json"', 'calibration = "x.json"')
    assert main(["run", str(_config(parts, nocal)), "--check"]) == 1
    assert "interrogator.calibration:" in capsys.readouterr().err
    pigeon = GOOD.replace('"ingest-small.rfbg"', '"carrier-pigeon://x"')
    assert main(["run", str(_config(parts, pigeon)), "--check"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.endswith("unknown scheme 'carrier-pigeon' (udp://host:port or a capture path)")
    assert len(err.splitlines()) == 1
    baddbc = GOOD.replace('"truck.dbc"', '"nowhere.dbc"')
    assert main(["run", str(_config(parts, baddbc)), "--check"]) == 1
    assert "nowhere.dbc: no such DBC file" in capsys.readouterr().err
    # --dbc replaces the table's, as for replay and can-info
    css = FIX / "j1939" / "css-electronics-j1939-demo.dbc"
    assert main(["run", str(_config(parts, baddbc)), "--check", "--dbc", str(css)]) == 0
    assert "vehicle speed: CCVS1.WheelBasedVehicleSpeed" in capsys.readouterr().out
