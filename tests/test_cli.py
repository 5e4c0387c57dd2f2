"""The command line's grammar: ``python -m railfbg``, a --help that imports no command module
(nor scipy, zenoh, cantools, python-can, numba, matplotlib), the command table in step with the
modules, exit codes (1 failure, 2 usage), logging levels, and one-line errors for a missing
compiled core or optional extra. Subprocesses where the import state matters; no timings."""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from railfbg import cli
from railfbg.cli import COMMAND_MODULES, COMMANDS, main

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("scipy", "zenoh", "cantools", "can", "numba", "matplotlib", "numpy", "distributed")
VECTOR_DBC = ROOT / "fixtures" / "j1939" / "vector-j1939-excerpt.dbc"
CANDUMP = ROOT / "fixtures" / "j1939" / "pretty_j1939-candump.log"


def _python(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def _blocked(modules: set[str], argv: list[str]) -> subprocess.CompletedProcess[str]:
    """``railfbg ARGV`` in a process where ``modules`` cannot be imported (as in an install
    without them)."""
    code = (
        "import sys\n"
        "class Block:\n"
        f"    names = {sorted(modules)!r}\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name in self.names or name.split('.')[0] in self.names:\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "from railfbg.cli import main\n"
        f"sys.exit(main({argv!r}))\n"
    )
    return _python(code)


def test_help_imports_no_command_module_nor_heavy_dependencies() -> None:
    code = (
        "import sys, railfbg.cli as c\n"
        "p = c.build_parser()\n"
        "text = p.format_help()\n"
        f"heavy = sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r})\n"
        "mods = sorted(m for m in sys.modules if m.startswith('railfbg.') and m != 'railfbg.cli')\n"
        "print(heavy, mods, all(name in text for name in c.COMMANDS))\n"
    )
    out = _python(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[] [] True"


def test_python_m_railfbg_and_its_help(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "railfbg", "--help"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and "replay" in r.stdout and "can-info" in r.stdout
    assert "--verbose" in r.stdout and "--quiet" in r.stdout
    r = subprocess.run(
        [sys.executable, "-m", "railfbg", "can-info", str(tmp_path / "none.log")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1
    assert r.stderr.strip() == f"railfbg can-info: {tmp_path / 'none.log'}: no such CAN log file"


def test_the_command_table_matches_the_modules() -> None:
    registered: dict[str, tuple[str, str | None]] = {}
    for module in COMMAND_MODULES:
        parser = argparse.ArgumentParser()
        sub = parser.add_subparsers()
        importlib.import_module(module).register(sub)
        for action in sub._choices_actions:
            registered[action.dest] = (module, action.help)
    assert registered == COMMANDS


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_each_command_builds_with_its_real_options(command: str) -> None:
    parser = cli.build_parser(command)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    real = sub.choices[command]
    nested = [a for a in real._actions if isinstance(a, argparse._SubParsersAction)]
    assert real.get_default("handler") is not None or nested  # calibrate has sub-commands
    # the others are listed, without loading their modules
    assert set(sub.choices) == set(COMMANDS)


def test_exit_codes_failure_1_usage_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["can-info", str(tmp_path / "nope.log")]) == 1
    assert capsys.readouterr().err.count("\n") == 1
    with pytest.raises(SystemExit) as e:  # argparse: an unknown option
        main(["can-info", str(CANDUMP), "--no-such-option"])
    assert e.value.code == 2
    # a bad value found after parsing (UsageError)
    assert main(["ingest-demo", "--duration-s", "-3"]) == 2
    assert "--duration-s must be between" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["can-info", str(CANDUMP), "--source-address", "300"])
    assert e.value.code == 2


def test_old_option_spellings_still_work(capsys: pytest.CaptureFixture[str]) -> None:
    """--speed/--distance (can-info) are hidden aliases of --speed-signal/--distance-signal."""
    argv = ["can-info", str(CANDUMP), "--dbc", str(VECTOR_DBC), "--json"]
    assert main([*argv, "--distance", "VD.TotalVehicleDistance"]) == 0
    import json

    info = json.loads(capsys.readouterr().out)
    assert info["signals"]["distance"] == "VD.TotalVehicleDistance (by name)"
    assert info["distance_m"] == {"first": 854_934_000.0, "last": 854_934_000.0}
    r = subprocess.run(
        [sys.executable, "-m", "railfbg", "can-info", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert "--speed-signal" in r.stdout and "--speed " not in r.stdout


def test_verbose_and_quiet_set_the_log_level() -> None:
    argv = ["can-info", str(CANDUMP), "--dbc", str(VECTOR_DBC), "--json"]
    loud = _blocked(set(), argv)
    assert loud.returncode == 0, loud.stderr
    assert "railfbg: WARNING: " in loud.stderr and "VECTOR__INDEPENDENT_SIG_MSG" in loud.stderr
    quiet = _blocked(set(), ["-q", *argv])
    assert quiet.returncode == 0 and quiet.stderr == ""


def test_a_missing_compiled_core_is_one_line() -> None:
    r = _blocked({"railfbg._core"}, ["record", "udp://127.0.0.1:0", "-o", "x.rfbg"])
    assert r.returncode == 1
    assert r.stderr.strip().splitlines() == [
        "railfbg: the compiled core (railfbg._core) is missing: install a railfbg wheel, or "
        "build it in a source tree with tools/setup (maturin develop --release)"
    ]
    r = _blocked({"railfbg._core"}, ["capture-info", str(ROOT / "fixtures" / "ingest-small.rfbg")])
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1
    assert "railfbg._core" in r.stderr and "Traceback" not in r.stderr


def test_a_missing_extra_names_the_pip_install(tmp_path: Path) -> None:
    r = _blocked({"numba"}, ["simulate", str(tmp_path / "s.toml"), "-o", str(tmp_path / "o")])
    assert r.returncode == 1
    assert r.stderr.strip() == (
        "railfbg simulate: this command needs numba: pip install railfbg[sim]"
    )
    r = _blocked(
        {"matplotlib"},
        [
            "-q",
            "can-info",
            str(CANDUMP),
            "--dbc",
            str(VECTOR_DBC),
            "--plot",
            str(tmp_path / "p.png"),
        ],
    )
    assert r.returncode == 1
    assert r.stderr.strip() == (
        "railfbg can-info: this command needs matplotlib: pip install railfbg[plots]"
    )
