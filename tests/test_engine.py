"""The threaded engine (crates/engine) end to end: capture replay and real UDP on loopback against
the same chain run in Python, injected faults counted exactly, lifecycle, errors, the recorder."""

from __future__ import annotations

import itertools
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from railfbg import _core
from railfbg.cli import main
from railfbg.dsp import Decimator, WaveletCascade
from railfbg.edge.engine import (
    EndOfStream,
    Engine,
    EngineConfig,
    FeatureBlock,
)
from railfbg.ingest import (
    Calibration,
    CaptureWriter,
    Converter,
    encode_frame,
    read_capture,
    write_capture,
)

T0 = 1_700_000_000_000_000_000
SPF = 256  # samples per datagram
CAL = Calibration.nominal(n_sets=2)


def counts_for(n: int, seed: int = 0) -> npt.NDArray[np.uint16]:
    """Valid photodiode counts uint16[n, 16]: a slow wobble plus noise, well inside the range."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None] / 1e6
    wobble = 4000 * np.sin(2 * np.pi * (7 + np.arange(16)) * t)
    c = 25000 + wobble + rng.normal(0, 300, size=(n, 16))
    return np.clip(c, 1000, 60000).astype(np.uint16)


def reference(counts: npt.NDArray[np.uint16]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Converter -> Decimator -> WaveletCascade in Python, one call each over all the counts:
    (acceleration [m, 6], details [6, levels, m], thresholded [6, levels, m])."""
    acc = Converter(CAL).process(counts)
    dec = np.stack(
        [Decimator(1e6, 1e3).process(np.ascontiguousarray(acc[:, c])) for c in range(6)], axis=1
    )
    casc = [WaveletCascade().process(np.ascontiguousarray(dec[:, c])) for c in range(6)]
    return (
        dec,
        np.stack([b.details for b in casc]),
        np.stack([b.thresholded for b in casc]),
    )


def joined(blocks: list[FeatureBlock]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return (
        np.concatenate([b.acceleration for b in blocks]),
        np.concatenate([b.details for b in blocks], axis=2),
        np.concatenate([b.thresholded for b in blocks], axis=2),
        np.concatenate([b.valid for b in blocks]),
    )


def threads_now() -> int:
    return len(os.listdir("/proc/self/task"))


def datagrams_for(counts: npt.NDArray[np.uint16], first_seq: int = 0) -> list[bytes]:
    layout = CAL.layout()
    return [
        encode_frame(layout, first_seq + k, T0 + k * SPF * 1000, counts[k * SPF : (k + 1) * SPF])
        for k in range(counts.shape[0] // SPF)
    ]


def send(port: int, datagrams: Iterable[bytes], burst: int = 16, pause_s: float = 0.001) -> int:
    """Send datagrams to 127.0.0.1:port, gently (a pause every ``burst``); returns how many."""
    n = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for d in datagrams:
            s.sendto(d, ("127.0.0.1", port))
            n += 1
            if n % burst == 0:
                time.sleep(pause_s)
    return n


def wait_for(cond: Callable[[], bool], timeout_s: float = 10.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("timed out waiting")
        time.sleep(0.01)


def drain(e: Engine) -> list[FeatureBlock]:
    out = []
    while True:
        try:
            b = e.next_block(2.0)
        except EndOfStream:
            return out
        assert b is not None, "no block within 2 s"
        out.append(b)


def udp_engine(**kw: object) -> Engine:
    return Engine(EngineConfig(source="udp://127.0.0.1:0", calibration=CAL, **kw))  # type: ignore[arg-type]


def port_of(e: Engine) -> int:
    assert e.info.local_addr is not None
    return int(e.info.local_addr.rsplit(":", 1)[1])


def test_capture_replay_equals_python_chain_and_ends_by_itself(tmp_path: Path) -> None:
    counts = counts_for(600_000)
    path = tmp_path / "c.rfbg"
    write_capture(path, counts, CAL.layout(), samples_per_frame=SPF, t0_ns=T0)
    before = threads_now()
    e = Engine.replay(path, CAL, block_samples=64)
    blocks = list(e)
    assert not e.running and threads_now() == before
    acc, det, thr, valid = joined(blocks)
    ra, rd, rt = reference(counts)
    assert acc.shape == ra.shape == (600, 6)
    np.testing.assert_allclose(acc, ra, rtol=0, atol=1e-12)
    np.testing.assert_allclose(det, rd, rtol=0, atol=1e-12)
    np.testing.assert_allclose(thr, rt, rtol=0, atol=1e-12)
    assert valid.all()
    assert [b.n for b in blocks] == [64] * 9 + [24]
    assert [b.index for b in blocks] == list(range(10))
    d = e.info.decimator_delay
    for b in blocks:
        assert b.t0_ns == T0 + round((b.first_sample - d) * 1e9 / 1e3)
    c = e.counters()
    assert (c.frames, c.samples, c.blocks, c.queue_drops) == (
        -(-len(counts) // SPF),
        600_000,
        10,
        0,
    )
    assert c.malformed_total == 0 and c.gap_samples == 0
    assert c.cpu_dsp_ns is not None and c.cpu_dsp_ns > 0
    with pytest.raises(EndOfStream):
        e.next_block(0.1)


def test_capture_damage_is_counted_and_good_frames_kept(tmp_path: Path) -> None:
    counts = counts_for(40 * SPF, seed=3)
    frames = datagrams_for(counts)
    bad = bytearray(frames[10])
    bad[100] ^= 0xFF
    path = tmp_path / "d.rfbg"
    with CaptureWriter(path, CAL.layout()) as w:
        for k, f in enumerate(frames):
            w.write_raw(bytes(bad) if k == 10 else f)
    with Engine.replay(path, CAL) as e:
        blocks = list(e)
    c = e.counters()
    assert c.malformed["crc"] == 1 and c.malformed_total == 1
    assert "CRC" in c.last_error
    assert c.gaps == 1 and c.gap_datagrams == 1 and c.gap_samples == SPF
    assert sum(b.n for b in blocks) == Decimator(1e6, 1e3).output_len(len(counts))
    assert not np.concatenate([b.valid for b in blocks]).all()


def test_udp_loopback_equals_python_chain() -> None:
    counts = counts_for(300 * SPF, seed=1)
    dgrams = datagrams_for(counts)
    before = threads_now()
    e = udp_engine()
    assert e.counters().socket_buffer_bytes > 0
    sent = send(port_of(e), dgrams)
    wait_for(lambda: e.counters().frames == sent)
    e.stop()
    blocks = drain(e)
    assert threads_now() == before
    acc, det, thr, valid = joined(blocks)
    ra, rd, rt = reference(counts)
    np.testing.assert_allclose(acc, ra, rtol=0, atol=1e-12)
    np.testing.assert_allclose(det, rd, rtol=0, atol=1e-12)
    np.testing.assert_allclose(thr, rt, rtol=0, atol=1e-12)
    assert valid.all()
    c = e.counters()
    assert c.gaps == c.reordered == c.duplicates == c.late == c.malformed_total == 0
    assert c.datagrams == sent and c.bytes == sum(len(d) for d in dgrams)


def test_udp_faults_are_counted_exactly_and_time_stays_aligned() -> None:
    n_dg = 2000
    counts = counts_for(n_dg * SPF, seed=2)
    good = datagrams_for(counts)
    other = Calibration.nominal(n_sets=1).layout()
    lost = {100, 101, 700}  # two gaps: a run of two and a single one
    swapped = [300, 320, 340]  # k and k+1 change places
    dups = [310, 330]  # sent twice
    late = 1300  # sent 40 datagrams after its place: given up on (a gap), then dropped
    order: list[bytes] = []
    k = 0
    while k < n_dg:
        if k in lost or k == late:
            k += 1
            continue
        if k in swapped:
            order += [good[k + 1], good[k]]
            k += 2
            continue
        order.append(good[k])
        if k in dups:
            order.append(good[k])
        if k == late + 40:
            order.append(good[late])
        if k == 350:
            order.append(b"XXXX" + good[k][4:])  # bad magic
            flipped = bytearray(good[k])
            flipped[500] ^= 1
            order.append(bytes(flipped))  # CRC
            order.append(good[k][:-10])  # truncated
            order.append(encode_frame(other, 9999, T0, counts[:SPF, :8]))  # wrong layout
        k += 1
    e = udp_engine()
    sent = send(port_of(e), order)
    wait_for(lambda: e.counters().datagrams == sent)
    e.stop()
    blocks = drain(e)
    c = e.counters()
    assert c.malformed == {"bad_magic": 1, "crc": 1, "truncated": 1, "header": 0, "layout": 1}
    assert "layout" in c.last_error
    assert c.duplicates == 2
    assert c.reordered == 3
    assert c.late == 1
    assert c.gaps == 3 and c.gap_datagrams == 4 and c.gap_samples == 4 * SPF
    # Time stays aligned: every sample is there, the blocks follow on without a jump.
    acc, det, thr, valid = joined(blocks)
    ra, rd, rt = reference(counts)
    assert acc.shape == ra.shape
    assert [b.first_sample for b in blocks] == list(range(0, acc.shape[0], 100))
    assert all(b1.t0_ns - b0.t0_ns == 100_000_000 for b0, b1 in itertools.pairwise(blocks))
    # Gap fill is flagged just after each gap (the decimator's support is ~35 outputs) and
    # nowhere else.
    ok = valid.all(axis=1)
    bad = np.flatnonzero(~ok)
    gap_ms = [(k * SPF) / 1000 for k in (100, 700, 1300)]
    assert all(any(g - 1 <= b <= g + 40 for g in gap_ms) for b in bad)
    assert all(any(g - 1 <= b <= g + 40 for b in bad) for g in gap_ms)
    # Wherever the output is valid the decimated acceleration is the clean run's, and so are
    # the cascade outputs once the cascade's memory (75 outputs at level 4) is clear of a fault.
    np.testing.assert_allclose(acc[ok], ra[ok], rtol=0, atol=1e-12)
    clean = np.array([ok[max(0, i - 80) : i + 1].all() for i in range(len(ok))])
    assert clean.sum() > len(ok) // 4
    np.testing.assert_allclose(det[:, :, clean], rd[:, :, clean], rtol=0, atol=1e-12)
    np.testing.assert_allclose(thr[:, :, clean], rt[:, :, clean], rtol=0, atol=1e-12)


def test_stop_mid_stream_delivers_the_last_partial_block_and_leaves_no_threads() -> None:
    before_py, before = threading.active_count(), threads_now()
    counts = counts_for(1000 * SPF // 4, seed=4)  # 64 ms: no whole 100-sample block
    e = udp_engine()
    assert e.running and threads_now() == before + 2
    sent = send(port_of(e), datagrams_for(counts))
    wait_for(lambda: e.counters().frames == sent)
    e.stop()
    assert not e.running
    blocks = drain(e)
    assert len(blocks) == 1 and blocks[0].n == Decimator(1e6, 1e3).output_len(len(counts))
    assert threads_now() == before and threading.active_count() == before_py
    e.stop()  # idempotent


def test_context_manager_and_drop_join_the_threads(tmp_path: Path) -> None:
    before = threads_now()
    with udp_engine() as e:
        assert e.next_block(0.05) is None  # nothing sent: a timeout, not the end
    assert threads_now() == before
    e2 = udp_engine()
    del e2
    assert threads_now() == before


def test_bad_config_and_start_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="block_samples"):
        EngineConfig(source="udp://127.0.0.1:0", calibration=CAL, block_samples=0)
    with pytest.raises(ValueError, match="pace"):
        EngineConfig(source="x.rfbg", calibration=CAL, pace="fast")  # type: ignore[arg-type]
    js = CAL.to_json()
    with pytest.raises(ValueError, match="block_samples"):
        _core.Engine("udp://127.0.0.1:0", js, block_samples=0)
    with pytest.raises(ValueError, match="jitter_datagrams"):
        _core.Engine("udp://127.0.0.1:0", js, jitter_datagrams=0)
    with pytest.raises(ValueError, match="bad rates"):
        _core.Engine("udp://127.0.0.1:0", js, fs_out=2e6)
    with pytest.raises(ValueError, match="thresholds"):
        _core.Engine("udp://127.0.0.1:0", js, thresholds=[1.0])
    with pytest.raises(ValueError, match="source"):
        _core.Engine("tcp://127.0.0.1:5", js)
    with pytest.raises(ValueError, match="calibration"):
        _core.Engine("udp://127.0.0.1:0", "{}")
    with pytest.raises(ValueError, match="timeout_s"), udp_engine() as e:
        e.next_block(float("nan"))
    with pytest.raises(OSError, match="opening capture"):
        Engine.replay(tmp_path / "missing.rfbg", CAL)
    (tmp_path / "junk.rfbg").write_bytes(b"not a capture at all, no header here")
    with pytest.raises(ValueError, match="not a railfbg capture"):
        Engine.replay(tmp_path / "junk.rfbg", CAL)
    wrong = tmp_path / "wrong.rfbg"
    write_capture(wrong, counts_for(SPF)[:, :8], Calibration.nominal(n_sets=1).layout())
    with pytest.raises(ValueError, match="channels"):
        Engine.replay(wrong, CAL)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        with pytest.raises(OSError, match=f"cannot listen on udp://127.0.0.1:{port}"):
            Engine(EngineConfig(source=f"udp://127.0.0.1:{port}", calibration=CAL))


def test_recorded_pace_follows_the_timestamps(tmp_path: Path) -> None:
    counts = counts_for(150_000, seed=5)  # 0.15 s
    path = tmp_path / "p.rfbg"
    write_capture(path, counts, CAL.layout(), samples_per_frame=SPF, t0_ns=T0)
    t = time.monotonic()
    with Engine.replay(path, CAL, pace="recorded") as e:
        blocks = list(e)
    # Not a timing assertion on the engine's speed: the replay cannot finish before the
    # capture's own span has passed.
    assert time.monotonic() - t >= 0.14
    np.testing.assert_allclose(joined(blocks)[0], reference(counts)[0], rtol=0, atol=1e-12)


def test_record_round_trip_restores_order(tmp_path: Path) -> None:
    counts = counts_for(120 * SPF, seed=6)
    good = datagrams_for(counts, first_seq=1000)
    order = list(good)
    order[20], order[21] = order[21], order[20]
    order.insert(50, good[49])
    order.insert(60, b"RFBG" + b"\0" * 30)
    path = tmp_path / "rec.rfbg"
    rec = _core.Recorder("udp://127.0.0.1:0", str(path))
    assert rec.local_addr is not None
    sent = send(int(rec.local_addr.rsplit(":", 1)[1]), order)
    wait_for(lambda: rec.counters()["datagrams"] == sent)
    c = rec.stop()
    assert c["frames_written"] == len(good)
    assert (c["reordered"], c["duplicates"], c["malformed"]["truncated"]) == (1, 1, 1)
    cap = read_capture(path)
    np.testing.assert_array_equal(cap.counts, counts)
    assert list(cap.frames.sequence) == list(range(1000, 1000 + len(good)))
    assert cap.stats["gaps"] == 0 and cap.stats["bad_frames"] == 0


def test_record_cli_writes_a_valid_capture(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cli.rfbg"
    assert main(["record", "udp://127.0.0.1:0", "-o", str(out), "--seconds", "0.3"]) == 0
    text = capsys.readouterr().out
    assert "recording udp://127.0.0.1:" in text and "0 frames" in text
    cap = read_capture(out)
    assert cap.n_samples == 0 and cap.stats["bad_frames"] == 0
    assert main(["record", "tcp://x:1", "-o", str(out)]) == 1
    assert main(["record", "udp://127.0.0.1:0", "-o", str(out), "--seconds", "-1"]) == 2


@pytest.mark.parametrize(
    ("sig", "inherited"),
    [
        (signal.SIGINT, signal.SIG_DFL),
        # A background job of a shell without job control starts with SIGINT ignored.
        (signal.SIGINT, signal.SIG_IGN),
        (signal.SIGTERM, signal.SIG_DFL),
    ],
    ids=["sigint", "sigint-inherited-ignored", "sigterm"],
)
def test_record_cli_ends_cleanly_on_a_signal_with_a_valid_file(
    tmp_path: Path, sig: signal.Signals, inherited: signal.Handlers
) -> None:
    import subprocess
    import sys

    out = tmp_path / "sigint.rfbg"
    proc = subprocess.Popen(
        [sys.executable, "-m", "railfbg.cli", "record", "udp://127.0.0.1:0", "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, inherited),
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first.startswith("recording udp://127.0.0.1:"), first
        port = int(first.split()[1].rsplit(":", 1)[1])
        counts = counts_for(50 * SPF, seed=7)
        send(port, datagrams_for(counts))
        time.sleep(0.3)
        proc.send_signal(sig)
        rest, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "50 frames" in rest
    cap = read_capture(out)
    np.testing.assert_array_equal(cap.counts, counts)


def test_blocks_python_does_not_take_are_dropped_and_counted() -> None:
    counts = counts_for(2000 * SPF, seed=8)  # 512 outputs: 5 whole blocks and a partial one
    e = udp_engine(queue_blocks=1)
    sent = send(port_of(e), datagrams_for(counts))
    wait_for(lambda: e.counters().frames == sent)
    e.stop()
    blocks = drain(e)
    c = e.counters()
    assert [b.index for b in blocks] == [0]
    assert c.blocks == 1 and c.queue_drops == 5
    assert c.gaps == 0 and c.ring_overrun_samples == 0


def test_a_sequence_restart_starts_a_new_time_base() -> None:
    a = counts_for(100 * SPF, seed=9)
    b = counts_for(100 * SPF, seed=10)
    layout = CAL.layout()
    t1 = T0 + 3_600_000_000_000  # an hour later
    second = [
        encode_frame(layout, 5_000_000 + k, t1 + k * SPF * 1000, b[k * SPF : (k + 1) * SPF])
        for k in range(100)
    ]
    e = udp_engine()
    sent = send(port_of(e), datagrams_for(a) + second)
    wait_for(lambda: e.counters().frames == sent)
    e.stop()
    blocks = drain(e)
    c = e.counters()
    assert c.restarts == 1 and c.gaps == 0 and c.gap_samples == 0
    n = Decimator(1e6, 1e3).output_len(100 * SPF)  # 25 outputs per stream: one partial block each
    assert [(x.index, x.first_sample, x.n) for x in blocks] == [(0, 0, n), (1, 0, n)]
    d = e.info.decimator_delay
    assert blocks[0].t0_ns == T0 + round(-d * 1e6)
    assert blocks[1].t0_ns == t1 + round(-d * 1e6)
    # The second stream starts from a fresh chain: it equals the chain run on it alone.
    np.testing.assert_allclose(blocks[1].acceleration, reference(b)[0], rtol=0, atol=1e-12)
