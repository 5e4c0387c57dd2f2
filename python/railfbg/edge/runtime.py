"""``railfbg run``: the edge daemon. Engine -> pipeline (detector per side) -> alerts.

One loop on the main thread takes the engine's blocks (the GIL is released while it waits),
runs the :class:`Pipeline`, and commits each block's alerts to the outbox in one transaction
(``publish_many``: durable before anything is sent); the publisher's own thread resends what the
wayside has not acknowledged and beats the heartbeat, which carries the engine's, the vehicle
bus's and the detector's counters. A stop (SIGTERM, SIGINT, or the ``stop`` event) drains: the
engine delivers its last partial block, the detectors close their open events, those alerts are
committed, and the publisher gets ``drain_s`` to have them acknowledged (at most
``STOP_DRAIN_S`` after a signal, so that the daemon is gone within 5 s of SIGTERM whatever the
link does: what is not acked stays in the outbox). After a crash, the next start resends whatever
the outbox holds. A start that fails half way closes what it opened, so the process can exit.
Logs are JSON lines on stderr.

Track memory (``[track_map]``): the car's map is read at start (a corrupt file stops the start
with one line naming it), merged with the fleet's map fetched from the wayside (``fetch``: at
start, the wayside out of reach is a warning; and whenever the collector announces a new version,
merged between blocks, railfbg.edge.mapsync), shared by both sides' detectors; a session is one
run: at its end (the stream's end or a stop by signal) the map learns the run, is written
atomically, and the run's site observations go to the outbox (railfbg.alerts.observations).
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from types import FrameType
from typing import Any, TextIO

from railfbg.alerts.fleetmap import check_map
from railfbg.alerts.observations import batches_of_run
from railfbg.alerts.publisher import Publisher, PublisherConfig
from railfbg.alerts.schema import AlertError, validate_for_outbox
from railfbg.alerts.signing import load_secret
from railfbg.detect.detector import Detector
from railfbg.detect.trackmap import TrackMap
from railfbg.edge.config import EdgeConfig
from railfbg.edge.engine import EndOfStream, Engine, EngineConfig, FeatureBlock
from railfbg.edge.pipeline import (
    BusOdometry,
    Detection,
    FixedSpeed,
    Odometry,
    Pipeline,
    load_detector,
)
from railfbg.ingest.calibration import Calibration

# Drain after a signal: with the engine's 0.2 s poll and the publisher's close, the process
# exits well inside the 5 s an init system gives before SIGKILL.
STOP_DRAIN_S = 2.0


class JsonLog:
    """Structured log lines: ``{"t": unix s, "event": ..., fields...}`` per line."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr

    def __call__(self, event: str, **fields: Any) -> None:
        line = json.dumps({"t": round(time.time(), 3), "event": event, **fields}, default=str)
        try:
            self.stream.write(line + "\n")
            self.stream.flush()
        except (OSError, ValueError):  # a closed stderr must not stop the detector
            pass


@dataclass
class RunReport:
    """What a run did, for the operator and for tests."""

    blocks: int = 0
    detections: list[Detection] = field(default_factory=list)
    engine: dict[str, Any] = field(default_factory=dict)
    vehicle: dict[str, Any] = field(default_factory=dict)
    sides: dict[str, Any] = field(default_factory=dict)
    published: int = 0
    outbox_depth: int = 0
    drained: bool = True
    track_map: dict[str, Any] = field(default_factory=dict)
    """With ``[track_map]``: sites, defects and runs of the map at the end, events known
    (not reported) and changes reported, site-observation parts queued, the fleet map
    version merged (0: none)."""


class Runtime:
    """The edge daemon's parts, started from one :class:`EdgeConfig`."""

    def __init__(
        self,
        config: EdgeConfig,
        *,
        log: Callable[..., None] | None = None,
        odometry: Odometry | None = None,
        detector: Detector | None = None,
    ) -> None:
        """``odometry`` and ``detector`` replace what the config names (a bench's replay,
        tests of the plumbing with a scorer that is not a model file)."""
        self.config = config
        self.log = log or JsonLog()
        ic = config.interrogator
        try:
            cal = Calibration.load(ic.calibration)
        except FileNotFoundError:
            raise ValueError(f"{ic.calibration}: no such calibration file") from None
        if detector is None:
            detector, version = load_detector(config.detector.model)
        else:
            version = "given"
        self.engine_config = EngineConfig.for_detector(
            detector,
            source=ic.source,
            calibration=cal,
            model=str(config.detector.model),
            pace="recorded" if ic.pace == "recorded" else "max",
            block_samples=ic.block_samples,
            queue_blocks=ic.queue_blocks,
            jitter_datagrams=ic.jitter_datagrams,
            recv_buffer_bytes=int(ic.recv_buffer_mib * (1 << 20)),
        )
        self.vehicle_bus: Any = None
        if odometry is None:
            if config.vehicle_bus is not None:
                from railfbg.vehicle.bus import VehicleBus

                self.vehicle_bus = VehicleBus(config.vehicle_bus)
                odometry = BusOdometry(self.vehicle_bus)
            elif config.fixed_speed_mps is not None:
                odometry = FixedSpeed(config.fixed_speed_mps)
        n_cols = 3 * len(cal.sets)
        dc = config.detector
        for name, col in (("left_column", dc.left_column), ("right_column", dc.right_column)):
            if col >= n_cols:
                raise ValueError(
                    f"{config.source_file}: detector.{name} = {col}, but the calibration "
                    f"gives {n_cols} acceleration columns"
                )
        self.track_map: TrackMap | None = None
        tc = config.track_map
        if tc is not None:
            # A corrupt file is a TrackMapError (a ValueError) naming it: the start stops.
            self.track_map = (
                check_map(TrackMap.load(tc.path), str(tc.path)) if tc.path.exists() else TrackMap()
            )
        self.map_version = 0  # the fleet map version merged into ours (0: none)
        self.mapsync: Any = None
        self.sites_queued = 0
        self.checkpoints = 0
        self._checkpoint_ns: int | None = None
        self.pipeline = Pipeline(
            detector,
            fleet=config.fleet,
            vehicle=config.vehicle,
            columns={"left": dc.left_column, "right": dc.right_column},
            odometry=odometry,
            model_version=version,
            excerpt_s=dc.excerpt_s,
            early=dc.early_alerts,
            track_map=self.track_map,
            rails=None if tc is None else {"left": tc.left_rail, "right": tc.right_rail},
            struck="all" if tc is None else tc.struck,
        )
        self.publisher: Publisher | None = None
        self.engine: Engine | None = None
        self.stop_event = threading.Event()

    def _health(self) -> dict[str, Any]:
        out: dict[str, Any] = {"sides": {s: asdict(v) for s, v in self.pipeline.stats.items()}}
        if self.engine is not None:
            out["engine"] = asdict(self.engine.counters())
        if self.vehicle_bus is not None:
            st = self.vehicle_bus.state()
            out["vehicle"] = {"status": st.status, "speed_mps": st.speed_mps}
        if self.track_map is not None:
            out["track_map"] = self._map_counts()
        return out

    def _map_counts(self) -> dict[str, Any]:
        st = self.pipeline.stats.values()
        return {
            **self.pipeline.map_counts(),
            "known": sum(v.known for v in st),
            "changes": sum(v.changes for v in st),
            "site_parts_queued": self.sites_queued,
            "checkpoints": self.checkpoints,
            "fleet_version": self.map_version,
        }

    def start(self) -> None:
        """Open the publisher, the vehicle bus and the engine (in that order: nothing the
        engine hands over can be lost for want of a place to put it)."""
        try:
            self._start()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Close whatever :meth:`start` opened (engine, vehicle bus, publisher); idempotent."""
        engine, self.engine = self.engine, None
        if engine is not None:
            engine.stop()
        if self.vehicle_bus is not None:
            self.vehicle_bus.stop()
        mapsync, self.mapsync = self.mapsync, None
        if mapsync is not None:
            mapsync.close()
        publisher, self.publisher = self.publisher, None
        if publisher is not None:
            publisher.close()

    def _start(self) -> None:
        a = self.config.alerts
        if a is not None:
            # The signing module's loader: the file holds the secret as hex (railfbg keys add).
            secret = load_secret(a.secret_file) if a.secret_file else None
            self.publisher = Publisher(
                PublisherConfig(
                    fleet=self.config.fleet,
                    vehicle=self.config.vehicle,
                    outbox_path=a.outbox,
                    link=a.link,
                    heartbeat_interval_s=self.config.health_interval_s,
                    secret=secret,
                )
            )
            self.publisher.health_extra = self._health
            held = len(self.publisher.outbox)
            if held:
                self.log("outbox_resend", alerts=held)
            tc = self.config.track_map
            if tc is not None and tc.fetch:
                self._start_mapsync(secret)
        if self.vehicle_bus is not None:
            self.vehicle_bus.start()
        self.engine = Engine(self.engine_config)
        self.log(
            "started",
            source=self.engine_config.source,
            local=self.engine.info.local_addr,
            model=self.pipeline.model_version,
            socket_buffer=self.engine.counters().socket_buffer_bytes,
        )

    def _start_mapsync(self, secret: bytes | None) -> None:
        from railfbg.edge.mapsync import FleetMapClient

        client = FleetMapClient(self.publisher, self.config.fleet, self.config.vehicle, secret)
        self.mapsync = client
        client.start()
        if client.fetch() is None and client.latest is None:
            # The car runs on its own map; a notice or the next start brings the fleet's.
            self.log("trackmap_fetch_failed", warning=client.last_error)
        self._merge_fleet_map()

    def _merge_fleet_map(self) -> None:
        """Merge a newer fetched fleet map into ours, in place (the detectors hold it)."""
        tm, client = self.track_map, self.mapsync
        if tm is None or client is None:
            return
        fm = client.take(self.map_version)
        if fm is None:
            return
        from railfbg.edge.mapsync import merge

        merged = merge(tm, fm)
        tm.sites, tm.runs = merged.sites, merged.runs
        self.map_version = fm.version
        self.log("trackmap_merged", version=fm.version, sites=len(tm), defects=len(tm.defects()))

    def _checkpoint(self, block: FeatureBlock) -> None:
        """Every ``checkpoint_s`` of stream time: the run's observations so far are sent
        (the map learns them at the run's end)."""
        tc = self.config.track_map
        if tc is None:
            return
        end_ns = block.t0_ns + round(block.n / self.pipeline.fs * 1e9)
        if self._checkpoint_ns is None:
            self._checkpoint_ns = block.t0_ns
        if end_ns - self._checkpoint_ns >= tc.checkpoint_s * 1e9 and self.pipeline.checkpoint():
            self._checkpoint_ns = end_ns
            self.checkpoints += 1
            self._send_runs()

    def _send_runs(self) -> None:
        runs, self.pipeline.runs = self.pipeline.runs, []
        if self.publisher is None:
            return
        for obs, span, alarms in runs:
            parts = batches_of_run(
                self.config.fleet,
                self.config.vehicle,
                obs,
                span,
                alarms,
                time.time_ns(),
                rails=self.pipeline.run_rails,
            )
            try:
                self.sites_queued += self.publisher.publish_sites(parts)
            except OSError as exc:
                self.log("outbox_error", error=str(exc), lost=[b.id for b in parts])

    def _end_run(self) -> None:
        """The run is over (the pipeline flushed): write the map, queue the observations."""
        tc, tm = self.config.track_map, self.track_map
        if tc is None or tm is None:
            return
        try:
            tm.save(tc.path)
        except OSError as exc:  # the map stays in memory; the next clean stop tries again
            self.log("trackmap_save_error", path=str(tc.path), error=str(exc))
        self._send_runs()

    def run(
        self,
        on_block: Callable[[FeatureBlock, list[Detection]], None] | None = None,
        drain_s: float = 5.0,
    ) -> RunReport:
        """Until the stream ends or :attr:`stop_event` is set; then drain and close."""
        if self.engine is None:
            self.start()
        engine = self.engine
        if engine is None:
            raise RuntimeError("the engine did not start")
        report = RunReport()
        stopping = False
        if self.stop_event.is_set():  # a signal during start
            drain_s = min(drain_s, STOP_DRAIN_S)
        try:
            while True:
                if self.stop_event.is_set() and not stopping:
                    stopping = True
                    drain_s = min(drain_s, STOP_DRAIN_S)
                    self.log("stopping")
                    engine.stop()  # the last partial block still comes
                try:
                    block = engine.next_block(0.2)
                except EndOfStream:
                    break
                if block is None:
                    continue
                report.blocks += 1
                if self.mapsync is not None:
                    self._merge_fleet_map()
                found = self.pipeline.process(block)
                self._emit(found, report)
                self._checkpoint(block)
                if on_block is not None:
                    on_block(block, found)
            self._emit(self.pipeline.flush(), report)
            self._end_run()
        finally:
            engine.stop()
            report.engine = asdict(engine.counters())
            report.sides = {s: asdict(v) for s, v in self.pipeline.stats.items()}
            if self.track_map is not None:
                report.track_map = self._map_counts()
            if self.vehicle_bus is not None:
                report.vehicle = asdict(self.vehicle_bus.counters())
                self.vehicle_bus.stop()
            mapsync, self.mapsync = self.mapsync, None
            if mapsync is not None:
                mapsync.close()
            if self.publisher is not None:
                report.drained = self.publisher.flush(drain_s)
                report.published = self.publisher.counters.published
                report.outbox_depth = len(self.publisher.outbox)
                self.publisher.close()
            self.log(
                "stopped",
                blocks=report.blocks,
                detections=len(report.detections),
                outbox=report.outbox_depth,
                drained=report.drained,
                gaps=report.engine.get("gaps"),
                malformed=report.engine.get("malformed"),
                queue_drops=report.engine.get("queue_drops"),
            )
        return report

    def _emit(self, found: list[Detection], report: RunReport) -> None:
        if not found:
            return
        report.detections += found
        for d in found:
            self.log(
                "detection",
                side=d.side,
                kind=d.alert.kind,
                stage=d.alert.stage,
                revises=d.alert.revises,
                score=round(d.alert.score, 3),
                odometer_m=round(d.alert.position.odometer_m, 2),
                latency_s=round(time.time() - d.t_s, 3),
                id=d.alert.id,
            )
        if self.publisher is not None:
            good = []
            for d in found:
                try:
                    good.append(validate_for_outbox(d.alert))
                except AlertError as exc:  # a detector bug: say so, keep detecting
                    self.log("alert_invalid", id=d.alert.id, reason=exc.reason, detail=exc.detail)
            try:
                self.publisher.publish_many(good)
            except OSError as exc:  # outbox disk full: these alerts are not durable, say so
                self.log("outbox_error", error=str(exc), lost=[a.id for a in good])

    def install_signals(self) -> None:
        """SIGTERM and SIGINT set :attr:`stop_event` (a second SIGINT is left to Python)."""

        def handler(signum: int, frame: FrameType | None) -> None:
            self.stop_event.set()
            if signum == signal.SIGINT:
                signal.signal(signal.SIGINT, signal.default_int_handler)

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
