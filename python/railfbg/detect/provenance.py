"""What a trained model was made with: the numeric stack's versions and the numeric pins in force.

A model trained from seeds is the same bit for bit only with the same package versions and the
same numerics: ``tools/numerics.env`` pins the simulator's compile target, numpy's SIMD loops,
libm's variants and BLAS's kernel and threads, so that the host's CPU and core count do not
reach the last bits (docs/detection.md, "Reproducing the shipped model"). The model file records
both (``training.environment``); nothing host-specific goes in, so the file itself stays
reproducible on another machine.
"""

from __future__ import annotations

import os
import platform
from collections.abc import Mapping
from importlib import metadata
from typing import Any

PACKAGES = ("numpy", "scipy", "numba", "llvmlite", "PyWavelets")
"""The packages whose versions decide a trained model's last bits (simulation, table, fit)."""

PINS = (
    "NUMBA_CPU_NAME",
    "NPY_DISABLE_CPU_FEATURES",
    "GLIBC_TUNABLES",
    "OPENBLAS_CORETYPE",
    "OPENBLAS_L2_SIZE",
    "OPENBLAS_NUM_THREADS",
    "OMP_NUM_THREADS",
)
"""The environment variables ``tools/numerics.env`` sets."""


def environment() -> dict[str, Any]:
    """The model file's ``training.environment``: Python's version, the machine's architecture
    (bits agree only within one), the :data:`PACKAGES` versions (None: not installed) and the
    :data:`PINS` as set (absent: not pinned)."""
    versions: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "packages": versions,
        "pins": {k: os.environ[k] for k in PINS if k in os.environ},
    }


def differences(recorded: Mapping[str, Any], now: Mapping[str, Any]) -> list[str]:
    """What differs between two :func:`environment` records ("numpy 2.4.6 -> 2.5.0", ...):
    empty when a model trained under ``now`` should match one recorded under ``recorded``."""
    out = []
    for key in ("python", "machine"):
        if recorded.get(key) != now.get(key):
            out.append(f"{key} {recorded.get(key)} -> {now.get(key)}")
    for group in ("packages", "pins"):
        a, b = recorded.get(group) or {}, now.get(group) or {}
        for name in sorted(set(a) | set(b)):
            if a.get(name) != b.get(name):
                out.append(f"{name} {a.get(name)} -> {b.get(name)}")
    return out


def compare_with(path: str) -> str:
    """One line for tools/train_default_model: how this environment differs from the one the
    model file at ``path`` was trained in."""
    from railfbg.detect.detector import FORMAT, VERSION
    from railfbg.detect.rbf import ModelFileError, load_npz

    try:
        _, meta = load_npz(path, FORMAT, (1, VERSION))
    except (OSError, ModelFileError) as exc:
        return f"differs from the committed model, which cannot be read ({exc})"
    recorded = meta.get("training", {}).get("environment")
    if not isinstance(recorded, dict):
        return "differs from the committed model (it records no environment: trained unpinned)"
    diff = differences(recorded, environment())
    if not diff:
        return (
            "differs from the committed model with the same versions and pins: not reproduced "
            "(a corpus or table cached from a run without the pins is reused as it is: delete "
            "them and run again)"
        )
    return "differs from the committed model, trained with other numerics: " + ", ".join(diff)
