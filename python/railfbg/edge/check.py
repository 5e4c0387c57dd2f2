"""``railfbg run --check``: load and validate everything ``run`` would use, without starting it.

:func:`check` opens each part the way the runtime does (calibration, model, capture or UDP
address, secret, outbox folder, DBC and its messages, CAN interface name, zenoh config) and
returns every problem found, each naming the file and field, rather than stopping at the first.
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass, field

from railfbg.edge.config import EdgeConfig


@dataclass
class CheckReport:
    """What ``--check`` found: ``problems`` (one line each) and ``notes`` on what was loaded."""

    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def check(cfg: EdgeConfig) -> CheckReport:
    """Every problem of ``cfg`` that would stop or cripple ``railfbg run``."""
    rep = CheckReport()
    where = cfg.source_file
    n_cols = _calibration(cfg, rep)
    _model(cfg, rep)
    if n_cols is not None:
        dc = cfg.detector
        for name, col in (("left_column", dc.left_column), ("right_column", dc.right_column)):
            if col >= n_cols:
                rep.problems.append(
                    f"{where}: detector.{name} = {col}, but the calibration gives {n_cols} "
                    f"acceleration columns (0..{n_cols - 1})"
                )
    _source(cfg, rep)
    _alerts(cfg, rep)
    _vehicle(cfg, rep)
    _track_map(cfg, rep)
    return rep


def _track_map(cfg: EdgeConfig, rep: CheckReport) -> None:
    tc = cfg.track_map
    if tc is None:
        return
    where = f"{cfg.source_file}: track_map.path"
    if not tc.path.exists():
        folder = tc.path.parent
        if not folder.is_dir() or not os.access(folder, os.W_OK):
            rep.problems.append(f"{where}: folder {folder} does not exist or is not writable")
        else:
            rep.notes.append(f"track map {tc.path}: none yet (made at the first run's end)")
        return
    from railfbg.alerts.fleetmap import check_map
    from railfbg.detect.trackmap import TrackMap, TrackMapError

    try:
        tm = check_map(TrackMap.load(tc.path), str(tc.path))
    except TrackMapError as exc:
        rep.problems.append(f"{where}: {exc}")
        return
    rep.notes.append(f"track map {tc.path}: {len(tm)} sites, {len(tm.defects())} defect sites")


def _calibration(cfg: EdgeConfig, rep: CheckReport) -> int | None:
    from railfbg.ingest.calibration import Calibration

    path = cfg.interrogator.calibration
    try:
        cal = Calibration.load(path)
    except (OSError, ValueError) as exc:
        rep.problems.append(f"{cfg.source_file}: interrogator.calibration: {exc}")
        return None
    rep.notes.append(f"calibration {path}: {len(cal.sets)} sensor sets")
    return 3 * len(cal.sets)


def _model(cfg: EdgeConfig, rep: CheckReport) -> None:
    from railfbg.edge.pipeline import load_detector

    try:
        _, version = load_detector(cfg.detector.model)
    except (OSError, ValueError, KeyError) as exc:
        rep.problems.append(f"{cfg.source_file}: detector.model: {exc}")
        return
    rep.notes.append(f"model {cfg.detector.model} ({version})")


def _source(cfg: EdgeConfig, rep: CheckReport) -> None:
    src = cfg.interrogator.source
    where = f"{cfg.source_file}: interrogator.source"
    if src.startswith("udp://"):
        host, _, port = src[len("udp://") :].rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            rep.problems.append(f"{where}: {src!r} is not udp://HOST:PORT")
            return
        try:
            socket.getaddrinfo(host.strip("[]"), int(port), type=socket.SOCK_DGRAM)
        except OSError as exc:
            rep.problems.append(f"{where}: cannot resolve {host!r}: {exc}")
            return
        rep.notes.append(f"source {src}")
        return
    from railfbg.ingest.capture import CaptureReader

    try:
        reader = CaptureReader(src, max_samples=1)
        block = reader.read_block()
    except (OSError, ValueError) as exc:
        rep.problems.append(f"{where}: {exc}")
        return
    if block is None:
        rep.problems.append(f"{where}: {src}: no frames in the capture")
        return
    rep.notes.append(f"source capture {src}")


def _alerts(cfg: EdgeConfig, rep: CheckReport) -> None:
    a = cfg.alerts
    if a is None:
        return
    where = cfg.source_file
    folder = a.outbox.parent
    if not folder.is_dir():
        rep.problems.append(f"{where}: alerts.outbox: folder {folder} does not exist")
    elif not os.access(folder, os.W_OK):
        rep.problems.append(f"{where}: alerts.outbox: folder {folder} is not writable")
    if a.secret_file is not None:
        from railfbg.alerts.signing import load_secret

        try:  # the same reader as the runtime's (the hex text is not the key)
            load_secret(a.secret_file)
        except ValueError as exc:
            rep.problems.append(f"{where}: alerts.secret_file: {exc}")
    try:
        a.link.to_zenoh()
    except (OSError, ValueError) as exc:
        rep.problems.append(f"{where}: alerts.link: {exc}")
    else:
        rep.notes.append(f"zenoh {a.link.describe()}")


def _vehicle(cfg: EdgeConfig, rep: CheckReport) -> None:
    vc = cfg.vehicle_bus
    if vc is None:
        return
    where = f"{cfg.source_file}: vehicle_can"
    import can

    known = set(getattr(can.interfaces, "VALID_INTERFACES", ()))
    if known and vc.interface not in known:
        rep.problems.append(
            f"{where}.interface: {vc.interface!r} is not a python-can interface "
            f"(known: {', '.join(sorted(known))})"
        )
    from railfbg.vehicle.codec import VehicleCodec
    from railfbg.vehicle.config import VehicleError

    try:
        codec = VehicleCodec(vc)
    except VehicleError as exc:
        rep.problems.append(f"{where}: {exc}")
        return
    rep.notes.extend(f"vehicle {kind}: {found}" for kind, found in codec.found.items())
    rep.notes.extend(f"vehicle warning: {w}" for w in codec.warnings)
