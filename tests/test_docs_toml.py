"""Every TOML block shown in docs/*.md and README.md loads through the real config loaders: an
edge config through ``EdgeConfig``, a ``[vehicle_can]`` table through ``VehicleConfig`` and the
DBC codec (with the packaged DBC where the example names a file that is not here). A block no
loader takes fails the test, so a new kind of example gets a loader here."""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import pytest

from railfbg.edge.config import EdgeConfig
from railfbg.vehicle import DEFAULT_DBC, VehicleCodec, VehicleConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
DOCS = [*sorted((ROOT / "docs").glob("*.md")), ROOT / "README.md"]
BLOCK = re.compile(r"^```toml\n(.*?)^```", re.M | re.S)


def _blocks() -> list[tuple[str, str]]:
    out = []
    for doc in DOCS:
        for i, m in enumerate(BLOCK.finditer(doc.read_text())):
            out.append((f"{doc.name}#{i + 1}", m.group(1)))
    return out


def _vehicle(table: Any, where: str) -> VehicleConfig:
    cfg = VehicleConfig.from_dict(table, where=where)
    if cfg.dbc is not None and not Path(cfg.dbc).is_file():
        cfg.dbc = str(DEFAULT_DBC)  # an example path (/etc/railfbg/car.dbc, truck.dbc)
    VehicleCodec(cfg)  # the messages and signals it names exist, or are found by SPN
    return cfg


def test_the_docs_have_toml_examples() -> None:
    names = {name.split("#")[0] for name, _ in _blocks()}
    assert {"vehicle.md", "edge.md"} <= names


@pytest.mark.parametrize(("where", "text"), _blocks(), ids=[n for n, _ in _blocks()])
def test_every_toml_block_loads(where: str, text: str, tmp_path: Path) -> None:
    data = tomllib.loads(text)
    if "fleet" in data:
        cfg = EdgeConfig.from_dict(data, where=where, base=tmp_path)
        if cfg.vehicle_bus is not None:
            _vehicle(data["vehicle_can"], f"{where}: vehicle_can")
    elif set(data) == {"vehicle_can"}:
        _vehicle(data["vehicle_can"], f"{where}: vehicle_can")
    else:
        pytest.fail(f"{where}: no loader for a TOML block with tables {sorted(data)}")
