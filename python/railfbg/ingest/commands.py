"""``railfbg`` subcommands of the ingest part: capture-info, calibrate (ingest-demo is the
bench's, in railfbg.testbed.commands)."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ingest subcommands to the ``railfbg`` parser."""
    p = sub.add_parser(
        "capture-info",
        help="summarise a capture file: layout, frames, damage",
        description="Stream a capture and print its layout and counters as JSON.",
    )
    p.add_argument("capture", type=Path)
    p.set_defaults(handler=_info)

    p = sub.add_parser(
        "calibrate",
        help="fit a grating polynomial or a tri-axial sensitivity matrix into a calibration",
        description=(
            "Fit calibration terms by least squares and write an updated calibration file. "
            "'grating' fits shift_nm = poly(ln(P_hi/P_lo)) from a reference wavelength sweep "
            "(CSV columns shift_nm,counts_lo,counts_hi). 'sensitivity' fits a set's 3x3 matrix "
            "from a shaker or tilt-table capture and the reference acceleration (CSV or .npy, "
            "n x 3 m/s^2, one row per capture sample)."
        ),
    )
    csub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    g = csub.add_parser("grating", help="fit one grating's wavelength polynomial")
    g.add_argument("--calibration", type=Path, required=True, help="calibration to update")
    g.add_argument("--grating", required=True, help="grating name, e.g. s0-z")
    g.add_argument("--sweep", type=Path, required=True)
    g.add_argument("--degree", type=int, default=3)
    g.add_argument("-o", "--output", type=Path, help="calibration to write (required)")
    g.set_defaults(required_output=True)
    g.add_argument("--out", type=Path, dest="output", help=argparse.SUPPRESS)
    g.set_defaults(handler=_calibrate_grating)
    s = csub.add_parser("sensitivity", help="fit one set's 3x3 sensitivity matrix")
    s.add_argument("--calibration", type=Path, required=True)
    s.add_argument("--set", type=int, required=True, dest="set_id")
    s.add_argument("--capture", type=Path, required=True)
    s.add_argument("--reference", type=Path, required=True)
    s.add_argument("-o", "--output", type=Path, help="calibration to write (required)")
    s.set_defaults(required_output=True)
    s.add_argument("--out", type=Path, dest="output", help=argparse.SUPPRESS)
    s.set_defaults(handler=_calibrate_sensitivity)


def _info(args: argparse.Namespace) -> int:
    from railfbg.errors import CommandError
    from railfbg.ingest import CaptureReader, FrameError
    from railfbg.progress import bar

    try:
        reader = CaptureReader(args.capture)
        # Progress in MB of sample data read against the file's size (frame headers aside).
        total_mb = max(int(os.path.getsize(args.capture) / 1e6), 1)
        show = bar(total_mb, "MB")
        read = 0
        first = last = None
        for blk in reader:
            read += blk.counts.nbytes
            show(min(int(read / 1e6), total_mb))
            if first is None and len(blk.frames):
                first = int(blk.frames.timestamp_ns[0])
            if len(blk.frames):
                last = int(blk.frames.timestamp_ns[-1])
    except (OSError, FrameError) as exc:
        raise CommandError(str(exc)) from None
    show(total_mb)
    info: dict[str, Any] = {
        "path": str(args.capture),
        "created_ns": reader.created_ns,
        "layout": reader.layout,
        "stats": reader.stats(),
        "first_frame_ns": first,
        "last_frame_ns": last,
        "errors": reader.errors()[:20],
    }
    print(json.dumps(info, indent=2))
    return 0


def _load_table(path: Path, columns: int) -> npt.NDArray[np.float64]:
    from railfbg.errors import CommandError

    try:
        if path.suffix == ".npy":
            data = np.load(path, allow_pickle=False)
        else:
            data = np.loadtxt(
                path, delimiter=",", comments="#", ndmin=2, skiprows=_header_rows(path)
            )
    except (OSError, ValueError) as exc:
        raise CommandError(f"{path}: {exc}") from None
    data = np.asarray(data, dtype=np.float64)
    if data.ndim != 2 or data.shape[1] != columns:
        raise CommandError(f"{path}: expected {columns} columns, found shape {data.shape}")
    if not np.all(np.isfinite(data)):
        bad = int(np.argwhere(~np.isfinite(data))[0][0])
        raise CommandError(f"{path}: row {bad + 1} is not a finite number")
    return data


def _header_rows(path: Path) -> int:
    with path.open() as f:
        first = f.readline()
    return 1 if any(c.isalpha() for c in first.replace("e", "").replace("E", "")) else 0


def _calibrate_grating(args: argparse.Namespace) -> int:
    from railfbg import _core
    from railfbg.errors import CommandError
    from railfbg.ingest import Calibration, CalibrationError

    try:
        cal = Calibration.load(args.calibration)
        g = cal.grating(args.grating)
    except (OSError, CalibrationError, KeyError) as exc:
        raise CommandError(str(exc)) from None
    sweep = _load_table(args.sweep, 3)
    lo, hi = g.channels
    c_lo, c_hi = cal.channels[lo], cal.channels[hi]
    p_lo = (sweep[:, 1] - c_lo.dark) * c_lo.gain
    p_hi = (sweep[:, 2] - c_hi.dark) * c_hi.gain
    ok = (p_lo > 0) & (p_hi > 0) & (sweep[:, 1] < 65535) & (sweep[:, 2] < 65535)
    if ok.sum() < args.degree + 2:
        raise CommandError(
            f"{args.sweep}: only {int(ok.sum())} usable sweep points "
            f"(above dark, below saturation) for degree {args.degree}"
        )
    r = np.log(p_hi[ok] / p_lo[ok])
    try:
        coef, rms, (r_min, r_max) = _core.fit_polynomial(
            np.ascontiguousarray(r), np.ascontiguousarray(sweep[ok, 0]), args.degree
        )
    except ValueError as exc:
        raise CommandError(f"{args.sweep}: {exc}") from None
    g.poly_nm = [float(c) for c in coef]
    g.ratio_range = (float(r_min), float(r_max))
    cal.save(args.output)
    print(
        f"{g.name}: {len(r)} points, rms residual {rms * 1e3:.4f} pm, "
        f"r in [{r_min:.3f}, {r_max:.3f}], coefficients {np.array2string(coef, precision=6)}"
    )
    print(f"wrote {args.output}")
    return 0


def _calibrate_sensitivity(args: argparse.Namespace) -> int:
    from railfbg import _core
    from railfbg.errors import CommandError
    from railfbg.ingest import Calibration, CalibrationError, Converter, FrameError, read_capture

    try:
        cal = Calibration.load(args.calibration)
        idx = [k for k, s in enumerate(cal.sets) if s.id == args.set_id]
        if not idx:
            raise CommandError(f"{args.calibration}: no set with id {args.set_id}")
        cap = read_capture(args.capture, on_error="stop")
    except (OSError, CalibrationError, FrameError) as exc:
        raise CommandError(str(exc)) from None
    ref = _load_table(args.reference, 3)
    if ref.shape[0] != cap.n_samples:
        raise CommandError(
            f"{args.reference}: {ref.shape[0]} rows, the capture has {cap.n_samples} samples"
        )
    strain = Converter(cal).strain(cap.counts)[:, 3 * idx[0] : 3 * idx[0] + 3] * 1e6
    ok = np.all(np.isfinite(strain), axis=1)
    try:
        s, rms = _core.fit_sensitivity(
            np.ascontiguousarray(ref[ok]), np.ascontiguousarray(strain[ok])
        )
    except ValueError as exc:
        raise CommandError(f"{args.capture}: {exc}") from None
    cal.sets[idx[0]].sensitivity = s.tolist()
    cal.save(args.output)
    print(
        f"set {args.set_id}: {int(ok.sum())} samples, rms residual "
        f"{np.array2string(rms, precision=4)} microstrain"
    )
    print(np.array2string(s, precision=5))
    print(f"wrote {args.output}")
    return 0
