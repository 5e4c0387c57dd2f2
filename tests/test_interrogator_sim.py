"""The simulated interrogator: a short trip played over real UDP on loopback and python-can's
virtual bus, checked from the receiving side."""

from __future__ import annotations

import json
import socket
import threading
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from railfbg import _core
from railfbg.cli import main
from railfbg.ingest import Calibration, Converter
from railfbg.sim import simulate
from railfbg.sim.interrogator import InterrogatorModel
from railfbg.testbed.interrogator_sim import PlayReport, TripSignal, play
from railfbg.testbed.trip import Trip, TripItem

FS = 1_000_000
SPD = 500


class Receiver:
    """Every datagram arriving on a loopback UDP socket, in arrival order, on a thread."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.url = f"udp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.datagrams: list[bytes] = []
        self.first = threading.Event()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            try:
                self.datagrams.append(self.sock.recv(1 << 16))
                self.first.set()
            except TimeoutError:
                if self._done.is_set():
                    return

    def close(self) -> list[bytes]:
        self._done.set()
        self._thread.join(timeout=10)
        self.sock.close()
        return self.datagrams


def _play(trip: Trip, **kw: object) -> tuple[PlayReport, list[bytes]]:
    rx = Receiver()
    try:
        report = play(trip, rx.url, max_pace=True, samples_per_datagram=SPD, **kw)  # type: ignore[arg-type]
    finally:
        got = rx.close()
    return report, got


def _classify(seqs: list[int], generated: int) -> dict[str, int]:
    """What a receiver makes of the arrival order: missing, duplicate and late datagrams."""
    seen: set[int] = set()
    top, dup, late = -1, 0, 0
    for s in seqs:
        if s in seen:
            dup += 1
            continue
        if s < top:
            late += 1
        seen.add(s)
        top = max(top, s)
    return {"lost": generated - len(seen), "duplicated": dup, "reordered": late}


SQUAT_AT = 12.0
TRIP = Trip(length=25.0, seed=3, items=(TripItem("squat", SQUAT_AT, rail="left", depth=1e-3),))


def test_a_short_trip_arrives_whole_and_converts_back(tmp_path: Path) -> None:
    cal_path, truth_path = tmp_path / "cal.json", tmp_path / "truth.json"
    report, got = _play(TRIP, calibration_out=cal_path, truth_out=truth_path)
    assert report.lost == report.duplicated == report.reordered == 0
    assert len(got) == report.sent == report.datagrams
    cal = Calibration.load(cal_path)
    layout = cal.layout()
    seqs, counts = [], []
    expect_first = 0
    for raw in got:
        lay, seq, ts, c = _core.decode_frame(raw)
        assert lay == layout
        seqs.append(seq)
        # Timestamps are those of 1 MS/s samples counted from t0.
        assert ts == report.t0_ns + expect_first * 1_000_000_000 // FS
        expect_first += c.shape[0]
        counts.append(c)
    assert seqs == list(range(report.datagrams))
    assert all(c.shape[0] == SPD for c in counts[:-1])
    allc = np.concatenate(counts)
    assert allc.shape[0] == report.samples == expect_first

    # An independent reference: the simulator on each rail over the whole trip, interpolated.
    accel = Converter(cal).process(allc)
    t = np.arange(allc.shape[0]) / FS
    ref = np.zeros_like(accel)
    for k, rail in enumerate(("left", "right")):
        r = simulate(TRIP.scenario(rail, 0.0, TRIP.duration))
        z = np.interp(t, r.t, r.acceleration["wheel"])
        ref[:, 3 * k + 2] = z
        ref[:, 3 * k + 1] = TRIP.lateral_fraction * z
        ref[:, 3 * k + 0] = TRIP.longitudinal_fraction * z
    model = InterrogatorModel(seed=TRIP.interrogator_seed)
    predicted = model.predicted_std(ref[::997])
    rms = np.sqrt(np.mean((accel - ref) ** 2, axis=0))
    assert np.all(rms < 1.1 * predicted), (rms, predicted)

    # The truth says where the squat is and when the wheel hits it; the impact is there.
    truth = json.loads(truth_path.read_text())
    (item,) = truth["items"]
    assert item["kind"] == "squat" and item["rail"] == "left"
    assert item["t_s"] == pytest.approx(SQUAT_AT / TRIP.speed)
    assert item["t_ns"] == report.t0_ns + item["sample"] * 1000
    left = np.abs(accel[:, 2])
    hit = int(np.argmax(left))
    assert item["sample"] <= hit <= item["sample"] + int(0.08 / TRIP.speed * FS)
    right = np.abs(accel[:, 5])
    assert left[hit] > 3 * right.max()


def test_injected_faults_are_what_the_receiver_sees(tmp_path: Path) -> None:
    trip = Trip(length=8.0, seed=5, irregularity=None)
    faults = {"loss": 0.03, "reorder": 0.03, "duplicate": 0.03, "fault_seed": 17}
    report, got = _play(trip, **faults)
    assert report.lost > 0 and report.duplicated > 0 and report.reordered > 0
    seqs = [_core.decode_frame(raw)[1] for raw in got]
    seen = _classify(seqs, report.datagrams)
    assert seen == {
        "lost": report.lost,
        "duplicated": report.duplicated,
        "reordered": report.reordered,
    }
    assert sorted(set(range(report.datagrams)) - set(seqs)) == report.lost_sequences
    assert len(got) == report.sent
    # Same seed, same faults; another seed, other faults.
    again, _ = _play(trip, **faults)
    assert again.lost_sequences == report.lost_sequences
    assert again.duplicated_sequences == report.duplicated_sequences
    assert again.reordered_sequences == report.reordered_sequences
    other, _ = _play(trip, **{**faults, "fault_seed": 18})
    assert other.lost_sequences != report.lost_sequences


def test_can_frames_carry_the_trip_speed() -> None:
    from railfbg.vehicle import default_codec

    channel = f"isim-{uuid.uuid4().hex[:8]}"
    trip = Trip(length=6.0, speed=12.0, irregularity=None)
    with can.Bus(interface="virtual", channel=channel) as rx:
        report, _ = _play(trip, can=f"virtual:{channel}", can_rate_hz=20.0)
        msgs = []
        while (m := rx.recv(timeout=0.2)) is not None:
            msgs.append(m)
    assert len(msgs) == report.can_frames > 0
    codec = default_codec()
    speeds, distances = [], []
    for m in msgs:
        r = codec.decode(m)
        readings = r if isinstance(r, tuple) else (r,)
        for x in readings:
            assert x is not None and hasattr(x, "kind"), x
            (speeds if x.kind == "speed" else distances).append(x.value)
    # One speed frame per 50 ms of trip time from t = 0 to the last sample; distance once a second.
    assert len(speeds) == report.samples * 20 // FS + 1
    assert np.allclose(speeds, trip.speed, atol=1 / 256 / 3.6)
    assert distances[0] == pytest.approx(0.0, abs=0.01)
    assert np.all(np.diff(distances) > 0)


def test_sections_agree_with_one_simulation_of_the_whole_track() -> None:
    items = (TripItem("squat", 21.0, "left"),)
    whole = Trip(length=60.0, seed=4, section_length=100.0, items=items)
    parts = whole.with_(section_length=20.0)

    def run(trip: Trip) -> np.ndarray:
        sig = TripSignal(trip)
        return np.concatenate([np.stack([lf, rt], axis=1) for _, lf, rt in sig.sections()])

    a, b = run(whole), run(parts)
    assert a.shape == b.shape == (whole.n_sim_samples(), 2)
    rel = np.sqrt(np.mean((a - b) ** 2, axis=0) / np.mean(a**2, axis=0))
    assert np.all(rel < [0.05, 0.03]), rel


def test_a_stop_event_ends_a_real_time_play() -> None:
    trip = Trip(length=20.0, irregularity=None)
    stop = threading.Event()
    rx = Receiver()

    def stop_soon() -> None:
        rx.first.wait(timeout=30)
        stop.wait(0.2)
        stop.set()

    threading.Thread(target=stop_soon, daemon=True).start()
    try:
        report = play(trip, rx.url, stop=stop)
    finally:
        rx.close()
    assert report.stopped
    assert 0 < report.samples < round(trip.duration * FS)


def test_the_command_line_plays_a_trip_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "trip.toml"
    path.write_text(
        'length = 5.0\nspeed = 10.0\nseed = 2\n\n[irregularity]\npsd = "fra"\ntrack_class = 5\n\n'
        '[[items]]\nkind = "break"\nposition = 2.5\nrail = "right"\n'
    )
    rx = Receiver()
    try:
        code = main(
            [
                "interrogator-sim", str(path), "--to", rx.url, "--max-pace",
                "--truth-out", str(tmp_path / "truth.json"),
                "--calibration-out", str(tmp_path / "cal.json"),
                "--report-out", str(tmp_path / "report.json"),
            ]
        )  # fmt: skip
    finally:
        got = rx.close()
    assert code == 0
    out = capsys.readouterr().out
    assert "datagrams" in out and "0 lost" in out
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["datagrams"] == len(got) == -(-report["samples"] // 250)
    assert json.loads((tmp_path / "truth.json").read_text())["items"][0]["rail"] == "right"
    Calibration.load(tmp_path / "cal.json")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("lenght = 100.0\n", r"unknown field\(s\) \['lenght'\]"),
        ("speed = 200.0\n", r"speed must be a number in \[0.5, 60.0\], got 200.0"),
        ("speed = 'fast'\n", r"speed must be a number"),
        (
            'length = 100.0\n[[items]]\nkind = "squat"\nposition = 150.0\n',
            r"items\[0\]\.position must be a number in \[0.0, 100.0\], got 150.0",
        ),
        (
            '[[items]]\nkind = "squat"\nposition = 10.0\nrail = "middle"\n',
            r"items\[0\]\.rail must be 'left', 'right' or 'both'",
        ),
        (
            '[[items]]\nkind = "squat"\nposition = 10.0\ndepht = 1e-3\n',
            r"items\[0\]: unknown field\(s\) \['depht'\]",
        ),
        ('[[items]]\nkind = "pothole"\nposition = 10.0\n', r"items\[0\]\.kind: unknown kind"),
        (
            '[[items]]\nkind = "squat"\nposition = 10.0\ndepth = 3.0\n',
            r"left rail: items\[0\]\.depth must be a number",
        ),
        ("[irregularity]\npsd = 'fra'\ntrack_class = 9\n", r"irregularity\.track_class"),
        ("length = [1, 2\n", r"not valid TOML"),
    ],
)
def test_bad_trip_files_name_the_field(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "trip.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        Trip.load(path)
    assert str(path) in str(info.value)


def test_bad_options_are_refused(tmp_path: Path) -> None:
    trip = Trip(length=5.0, irregularity=None)
    with pytest.raises(ValueError, match="udp://"):
        play(trip, "tcp://127.0.0.1:1")
    with pytest.raises(ValueError, match="loss must be a probability"):
        play(trip, "udp://127.0.0.1:9", loss=1.5)
    with pytest.raises(ValueError, match="fit a UDP datagram"):
        play(trip, "udp://127.0.0.1:9", samples_per_datagram=5000)
    with pytest.raises(ValueError, match="virtual:vcan0"):
        play(trip, "udp://127.0.0.1:9", can="vcan0")


def test_the_command_line_reports_a_bad_trip_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["interrogator-sim", str(tmp_path / "missing.toml")]) == 1
    err = capsys.readouterr().err
    assert "missing.toml: cannot read the trip file" in err
