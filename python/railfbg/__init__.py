"""railfbg: on-board rail defect detection from fiber Bragg grating axle-box sensors.

Subpackages (imported on demand so that the pure-Python parts work without the compiled core):

- ``railfbg.ingest``: interrogator frames and capture files, counts -> acceleration (Rust).
- ``railfbg.dsp``: ring buffer, decimation and the streaming wavelet cascade (Rust).
- ``railfbg.sim``: the wheel/rail simulator and the interrogator forward model.
- ``railfbg.detect``, ``railfbg.alerts``, ``railfbg.vehicle``, ``railfbg.edge``.
"""

from __future__ import annotations

from typing import Any

__all__ = ["__version__"]


def __getattr__(name: str) -> Any:
    # importlib.metadata costs ~50 ms: read the version only when someone asks for it.
    if name == "__version__":
        from importlib import metadata

        try:
            version = metadata.version("railfbg")
        except metadata.PackageNotFoundError:  # running from a source tree without an install
            version = "0+unknown"
        globals()["__version__"] = version
        return version
    raise AttributeError(f"module 'railfbg' has no attribute {name!r}")
