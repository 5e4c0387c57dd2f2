"""The numerics a model was trained with (railfbg.detect.provenance) and the pins that make a
retrain bit-reproducible across machines (tools/numerics.env)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy

from railfbg.detect import provenance
from railfbg.detect.detector import Detector

ROOT = Path(__file__).resolve().parents[1]


def test_environment_records_the_installed_versions_and_only_the_pins_set(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    for k in provenance.PINS:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    monkeypatch.setenv("UNRELATED", "x")
    env = provenance.environment()
    assert env["packages"]["numpy"] == np.__version__
    assert env["packages"]["scipy"] == scipy.__version__
    assert env["pins"] == {"OPENBLAS_NUM_THREADS": "1"}
    assert env["machine"] and env["python"] == ".".join(map(str, sys.version_info[:3]))
    json.dumps(env)  # it goes into the model file's JSON


def test_differences_name_each_change() -> None:
    a = {"python": "3.11.7", "machine": "x86_64", "packages": {"numpy": "2.4.6", "numba": "0.68"},
         "pins": {"NUMBA_CPU_NAME": "generic"}}  # fmt: skip
    assert provenance.differences(a, a) == []
    b = {**a, "machine": "aarch64", "packages": {"numpy": "2.5.0", "numba": "0.68"}, "pins": {}}
    assert provenance.differences(a, b) == [
        "machine x86_64 -> aarch64",
        "numpy 2.4.6 -> 2.5.0",
        "NUMBA_CPU_NAME generic -> None",
    ]


def test_compare_with_says_why_a_retrain_differs(tmp_path: Path) -> None:
    det = Detector.load()
    path = tmp_path / "m.npz"
    dataclasses.replace(det, meta={**det.meta, "environment": provenance.environment()}).save(path)
    assert "same versions and pins: not reproduced" in provenance.compare_with(str(path))
    old = provenance.environment()
    old["packages"] = {**old["packages"], "numpy": "1.0.0"}
    dataclasses.replace(det, meta={**det.meta, "environment": old}).save(path)
    assert f"numpy 1.0.0 -> {np.__version__}" in provenance.compare_with(str(path))
    dataclasses.replace(det, meta={k: v for k, v in det.meta.items() if k != "environment"}).save(
        path
    )
    assert "records no environment" in provenance.compare_with(str(path))
    path.write_bytes(b"not a model")
    assert "cannot be read" in provenance.compare_with(str(path))


def test_numerics_env_turns_off_what_follows_the_host() -> None:
    # Each of these changed a retrained committee on one machine (docs/detection.md): numpy's
    # dispatched SIMD loops, numba's host CPU target, BLAS threads. The check fails when a new
    # numpy dispatches to a target the file does not name.
    probe = (
        "import json, os, numba, numpy._core._multiarray_umath as m; print(json.dumps(["
        "[k for k in m.__cpu_dispatch__ if m.__cpu_features__.get(k)], numba.config.CPU_NAME,"
        " os.environ['OPENBLAS_NUM_THREADS']]))"
    )
    r = subprocess.run(
        ["bash", "-c", f'source tools/numerics.env && "{sys.executable}" -c "{probe}"'],
        cwd=ROOT, capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    dispatched, cpu, threads = json.loads(r.stdout)
    assert dispatched == [] and cpu == "generic" and threads == "1"
