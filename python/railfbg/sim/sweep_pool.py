"""The local process pool of a sweep: shards on forked workers, surviving a worker that dies.

``ProcessPoolExecutor`` breaks as a whole when one worker dies (killed, out of memory, a crash
in compiled code): every pending future raises ``BrokenProcessPool`` and the other workers are
sent SIGTERM. To name the shard that broke it and lose nothing else, a worker marks the shard
it is on with a file ``<shard>.running`` (its pid), removed when the shard is written; a worker
that gets SIGTERM (the pool tearing itself down) removes its marker before it dies. After a
break, a shard still marked was on the worker that died some other way: it is reported lost
(a rerun of the sweep runs it again); the other unfinished shards go to a fresh pool.
"""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from types import FrameType

from railfbg.sim.shard import ShardDone, ShardLost, ShardTask, describe_error, run_shard

MAX_RESTARTS = 20
"""Fresh pools after a break before the shards left are given up (reported lost)."""

MARKER_SUFFIX = ".running"

_marker: str | None = None  # this worker's current marker file


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    # The pool terminates every worker when one has died: this one is not the culprit.
    if _marker is not None:
        with contextlib.suppress(OSError):
            os.unlink(_marker)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    os.kill(os.getpid(), signal.SIGTERM)


def _init_worker() -> None:
    signal.signal(signal.SIGTERM, _on_sigterm)


def _task(passes: list[dict[str, object]], path: str, only: list[int] | None) -> ShardDone:
    global _marker
    marker = path + MARKER_SUFFIX
    with open(marker, "w") as f:
        f.write(str(os.getpid()))
    _marker = marker
    try:
        return run_shard(passes, path, only)
    finally:
        _marker = None
        with contextlib.suppress(OSError):
            os.unlink(marker)


def run_pool(todo: list[ShardTask], workers: int) -> Iterator[ShardDone | ShardLost]:
    """Run ``todo`` on ``workers`` forked processes; yield each shard as it ends (finished, or
    lost with the reason). A dead worker costs only its own shard: the rest is run again."""
    pending = list(todo)
    restarts = 0
    for _, path, _ in pending:
        # Left by a run that was itself killed: not this run's evidence of a dead worker.
        with contextlib.suppress(OSError):
            os.unlink(path + MARKER_SUFFIX)
    while pending:
        unfinished: list[ShardTask] = []
        pool = ProcessPoolExecutor(max_workers=min(workers, len(pending)), initializer=_init_worker)
        try:
            futures = {pool.submit(_task, *task): task for task in pending}
            for fut in as_completed(futures):
                task = futures[fut]
                try:
                    result = fut.result()
                except BrokenProcessPool:
                    unfinished.append(task)
                    continue
                except Exception as exc:  # the shard's own task failed (e.g. disk full)
                    yield ShardLost(task[1], describe_error(exc))
                    continue
                yield result
        except BaseException:
            # Interrupted (Ctrl-C, or the consumer stopped): do not run what is still queued.
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        # Waits for the workers the broken pool terminates: their SIGTERM handlers have then
        # removed their markers.
        pool.shutdown(wait=True)
        pending = []
        for task in unfinished:
            marker = Path(task[1] + MARKER_SUFFIX)
            try:
                pid = marker.read_text().strip()
            except OSError:
                pending.append(task)
                continue
            with contextlib.suppress(OSError):
                marker.unlink()
            yield ShardLost(
                task[1],
                f"the worker process (pid {pid}) died while simulating this shard "
                "(killed, out of memory, or a crash)",
            )
        if pending:
            restarts += 1
            if restarts > MAX_RESTARTS:
                for task in pending:
                    yield ShardLost(
                        task[1], f"the process pool broke {MAX_RESTARTS} times; not run"
                    )
                return
