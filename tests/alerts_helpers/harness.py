"""Processes, ports and a cuttable TCP link for the alerts tests (all real: no mocks)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import zenoh

HERE = Path(__file__).resolve().parent
EDGE = HERE / "edge.py"
# The real ``railfbg`` CLI frame (railfbg.cli.main), which imports only the module of the
# command run (for ``collect``, also the dashboard's, which adds ``--http``).
RAILFBG = [sys.executable, "-m", "railfbg.cli"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 nobody listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def wait_until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll until ``pred()``; AssertionError naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    if not pred():
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Proc:
    """A child process whose stdout and stderr lines are collected by reader threads."""

    def __init__(self, argv: list[str], name: str) -> None:
        self.name = name
        self.argv = argv
        env = dict(os.environ, PYTHONUNBUFFERED="1", RUST_LOG="error")
        self.p = subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            start_new_session=True,
        )
        self.out: list[str] = []
        self.err: list[str] = []
        for stream, sink in ((self.p.stdout, self.out), (self.p.stderr, self.err)):
            threading.Thread(target=self._read, args=(stream, sink), daemon=True).start()

    @staticmethod
    def _read(stream: Any, sink: list[str]) -> None:
        for line in stream:
            sink.append(line.rstrip("\n"))

    def wait_line(self, prefix: str, timeout_s: float, stream: str = "out", n: int = 1) -> None:
        lines = self.out if stream == "out" else self.err

        def ok() -> bool:
            if self.p.poll() is not None and sum(x.startswith(prefix) for x in lines) < n:
                raise AssertionError(f"{self.name} exited {self.p.returncode}: {self.tail()}")
            return sum(x.startswith(prefix) for x in lines) >= n

        wait_until(ok, timeout_s, f"{self.name} to print {n}x {prefix!r}; {self.tail()}")

    def tail(self) -> str:
        return f"stdout {self.out[-5:]} stderr {self.err[-10:]}"

    def kill(self) -> None:
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGKILL)
        self.p.wait(timeout=10)

    def stop(self, timeout_s: float = 15) -> int:
        """SIGTERM and wait; SIGKILL if it does not go."""
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
        try:
            return self.p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"{self.name} did not stop on SIGTERM: {self.tail()}") from None

    def wait(self, timeout_s: float) -> int:
        try:
            rc = self.p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(
                f"{self.name} still running after {timeout_s} s: {self.tail()}"
            ) from None
        time.sleep(0.05)  # let the reader threads take the last lines
        return rc

    def committed(self) -> list[str]:
        return [x.split()[1] for x in self.out if x.startswith("committed ")]

    def healths(self) -> list[dict[str, Any]]:
        return [json.loads(x[len("health ") :]) for x in self.out if x.startswith("health ")]


def start_collector(db: Path, port: int, *extra: str, scheme: str = "tcp") -> Proc:
    """``railfbg collect`` listening on 127.0.0.1:port; returns once it says it is ready."""
    argv = [*RAILFBG, "collect", "--db", str(db)]
    argv += ["--listen", f"{scheme}/127.0.0.1:{port}", *extra]
    if "--keys" not in extra:
        argv.append("--insecure")  # these tests are about delivery, not authentication
    proc = Proc(argv, "collector")
    proc.wait_line("railfbg collect:", 20, stream="err")
    return proc


def collector_stats(proc: Proc) -> dict[str, Any]:
    """The JSON counters ``railfbg collect`` prints when it exits."""
    lines = [x for x in proc.out if x.startswith("{")]
    assert lines, f"collector printed no stats: {proc.tail()}"
    return dict(json.loads(lines[-1]))


def start_edge(outbox: Path, connect: list[str], *extra: str) -> Proc:
    argv = [sys.executable, str(EDGE), "--outbox", str(outbox)]
    for c in connect:
        argv += ["--connect", c]
    return Proc(argv + list(extra), "edge")


def stored_ids(db: Path) -> list[str]:
    """Alert ids in a collector database, read as a separate SQLite reader."""
    if not db.exists():
        return []
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return [r[0] for r in con.execute("SELECT id FROM alerts")]
    except sqlite3.OperationalError:
        return []
    finally:
        con.close()


def ids(prefix: str, start: int, count: int) -> set[str]:
    return {f"{prefix}-{i:06d}" for i in range(start, start + count)}


@contextlib.contextmanager
def session(connect: str, mode: str = "peer", **auth: str) -> Iterator[zenoh.Session]:
    """A zenoh session of the test process itself."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", "[]")
    cfg.insert_json5("connect/endpoints", json.dumps([connect]))
    if auth:
        cfg.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    s = zenoh.open(cfg)
    try:
        yield s
    finally:
        s.close()


class TcpLink:
    """A TCP forwarder from a local port to ``target_port`` that can be cut and restored.

    Cutting closes every forwarded connection and the listening socket, as a tunnel would: the
    edge sees its link drop and its reconnects refused until :meth:`restore`.
    """

    def __init__(self, target_port: int) -> None:
        self.target = target_port
        self.port = free_port()
        self._lock = threading.Lock()
        self._socks: list[socket.socket] = []
        self._listener: socket.socket | None = None
        self.restore()

    def restore(self) -> None:
        ls = socket.socket()
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind(("127.0.0.1", self.port))
        ls.listen(8)
        self._listener = ls
        threading.Thread(target=self._accept, args=(ls,), daemon=True).start()

    def _accept(self, ls: socket.socket) -> None:
        while True:
            try:
                a, _ = ls.accept()
            except OSError:
                return
            try:
                b = socket.create_connection(("127.0.0.1", self.target), timeout=2)
            except OSError:
                a.close()
                continue
            with self._lock:
                self._socks += [a, b]
            for src, dst in ((a, b), (b, a)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        if self._listener is not None:
            # close() alone does not wake a thread blocked in accept() and the port would keep
            # accepting; shutdown() does.
            with contextlib.suppress(OSError):
                self._listener.shutdown(socket.SHUT_RDWR)
            self._listener.close()
            self._listener = None
        with self._lock:
            socks, self._socks = self._socks, []
        for s in socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def close(self) -> None:
        self.cut()
