"""Every candidate of a corpus, at every noise variant, computed once: what training, calibration,
held-out folds and evaluation all select from.

Each pass is run through the detector's own front end and candidate stage (the code the car
runs) once per *variant*: an SNR (power ratio, None = noise-free) and a sensor
(:class:`railfbg.detect.dataset.SensorNoise`: gain, noise colour, spikes). Each candidate keeps its
feature vectors (final and early look), its samples, where the wheel was at its impact, and its
label (the highest target over its span: 0 none, 1 crack or squat, 2 break). Each run keeps what
evaluation needs of its pass: the items, the speed, the plain track covered and the physics tags.

A detector's events on a pass are exactly its candidates that the networks call a defect (no
other state is involved), so classifying a table's rows gives the events ``Detector.detect``
would give on the same noisy signal, without running the signal again: a test checks it.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg.detect.candidates import Candidate, CandidateStream
from railfbg.detect.config import FeatureConfig
from railfbg.detect.corpus import Pass, read_passes
from railfbg.detect.dataset import SensorNoise, add_sensor_noise, targets
from railfbg.detect.features import ScaleStream
from railfbg.detect.flats import series_mask

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

LABEL_LEVELS = {0.7: 1, 1.0: 2}
"""Target level (railfbg.detect.dataset.TARGETS) -> class index (none 0, crack 1, break 2)."""


@dataclass(frozen=True)
class Variant:
    """One noise condition a pass is run at: ``snr`` (None = none) and the ``sensor``."""

    snr: float | None
    sensor: SensorNoise = field(default_factory=SensorNoise)

    def to_dict(self) -> dict[str, Any]:
        s = self.sensor
        return {
            "snr": self.snr,
            "gain": s.gain,
            "colour": s.colour,
            "spikes_per_s": s.spikes_per_s,
            "spike_snr": s.spike_snr,
        }


@dataclass
class Table:
    """Candidates (one row each) and runs (one per pass and variant); see the module doc.

    Rows: ``x`` float64[n, features], ``early`` float64[n, features] (NaN where the candidate
    had no early look), ``label`` int64[n], ``run`` int64[n] (index into the runs), ``impact``
    int64[n] (sample), ``position`` float64[n] (m, the wheel at the impact), ``amplitude``
    float64[n] (model units). Runs: ``runs`` dicts with ``pass``, ``variant``, ``speed``,
    ``items``, ``tags``, ``x0``/``x1`` (m, the pass's first and last wheel position)."""

    x: FloatArray
    early: FloatArray
    label: IntArray
    run: IntArray
    impact: IntArray
    position: FloatArray
    amplitude: FloatArray
    runs: list[dict[str, Any]]
    meta: dict[str, Any]

    def select_runs(self, keep: Callable[[dict[str, Any]], bool]) -> Table:
        """The table of the runs for which ``keep(run)`` is true (runs renumbered)."""
        return self.select_mask(np.array([bool(keep(r)) for r in self.runs], dtype=bool))

    def select_mask(self, mask: npt.NDArray[np.bool_]) -> Table:
        """The table of the runs where ``mask`` (bool[runs]) is true (runs renumbered)."""
        new_index = np.cumsum(mask) - 1
        rows = mask[self.run] if self.run.size else np.zeros(0, dtype=bool)
        return Table(
            self.x[rows],
            self.early[rows],
            self.label[rows],
            new_index[self.run[rows]].astype(np.int64),
            self.impact[rows],
            self.position[rows],
            self.amplitude[rows],
            [r for r, m in zip(self.runs, mask, strict=True) if m],
            dict(self.meta),
        )

    def run_rows(self) -> list[IntArray]:
        """Per run, the indices of its rows, in the order its candidates closed."""
        order = np.argsort(self.run, kind="stable")
        bounds = np.searchsorted(self.run[order], np.arange(len(self.runs) + 1))
        return [order[bounds[r] : bounds[r + 1]] for r in range(len(self.runs))]

    def flat_series(self) -> npt.NDArray[np.bool_]:
        """bool[n]: the rows that end a wheel flat's series of strikes behind them, as the
        back end finds them (railfbg.detect.flats; each run's candidates in the order they
        closed). Their defect calls are set aside."""
        flat = np.zeros(self.run.size, dtype=bool)
        for rows in self.run_rows():
            flat[rows] = series_mask(self.position[rows])
        return flat

    def save(self, path: str | Path) -> None:
        np.savez_compressed(
            Path(path),
            x=self.x,
            early=self.early,
            label=self.label,
            run=self.run,
            impact=self.impact,
            position=self.position,
            amplitude=self.amplitude,
            runs_json=np.array(json.dumps(self.runs)),
            meta_json=np.array(json.dumps(self.meta)),
        )

    @classmethod
    def load(cls, path: str | Path) -> Table:
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as z:
                return cls(
                    z["x"],
                    z["early"],
                    z["label"].astype(np.int64),
                    z["run"].astype(np.int64),
                    z["impact"].astype(np.int64),
                    z["position"],
                    z["amplitude"],
                    json.loads(str(z["runs_json"])),
                    json.loads(str(z["meta_json"])),
                )
        except (OSError, ValueError, KeyError) as exc:
            raise ValueError(f"{p}: not a candidate table ({exc})") from None


def label_of(y: FloatArray, c: Candidate) -> int:
    """A candidate's class from the per-sample targets over its span."""
    top = float(y[c.start : max(c.end, c.start + 1)].max())
    return LABEL_LEVELS.get(top, 0)


def run_candidates(
    p: Pass, fc: FeatureConfig, variant: Variant, rng: np.random.Generator
) -> tuple[list[Candidate], FloatArray]:
    """The candidates the detector finds in pass ``p`` read by ``variant``'s sensor, and the
    noisy signal (model units) they came from."""
    if p.fs != fc.fs:
        raise ValueError(f"pass sampled at {p.fs} Hz, the features want {fc.fs} Hz")
    noisy = add_sensor_noise(p.accel - p.accel.mean(), variant.snr, variant.sensor, p.fs, rng)
    x = noisy * fc.input_scale
    scales = ScaleStream(fc.wavelet, fc.levels)
    cands = CandidateStream(fc.levels, fc.fs, fc.candidates)
    out = cands.process(scales.process(x)[1])
    items = out + cands.process(scales.flush()[1]) + cands.flush()
    return [c for c in items if isinstance(c, Candidate)], noisy


def variant_rng(seed: int, pass_index: int, k: int) -> np.random.Generator:
    """The noise of run (pass, variant k): the same whichever process computes it."""
    return np.random.default_rng([seed, pass_index, k])


def _one_pass(
    args: tuple[int, Pass, FeatureConfig, Sequence[Variant], int, float, float],
) -> tuple[list[dict[str, Any]], list[tuple[Any, ...]]]:
    index, p, fc, variants, seed, response_s, lead_s = args
    y = targets(p, response_s, lead_s=lead_s)
    nan_row = np.full(fc.n_features, np.nan)
    runs: list[dict[str, Any]] = []
    rows: list[tuple[Any, ...]] = []
    for k, v in enumerate(variants):
        cands, _ = run_candidates(p, fc, v, variant_rng(seed, index, k))
        runs.append(
            {
                "pass": index,
                "variant": k,
                "speed": p.speed,
                "items": p.items,
                "tags": p.scenario.get("tags", {}),
                "x0": float(p.x[0]),
                "x1": float(p.x[-1]),
                "fs": p.fs,
            }
        )
        for c in cands:
            ef = nan_row if c.early_features is None else c.early_features
            pos = float(p.x[min(c.impact, p.x.size - 1)])
            rows.append((k, c.features, ef, label_of(y, c), c.impact, pos, c.amplitude))
    return runs, rows


def build(
    passes: Iterable[Pass],
    fc: FeatureConfig,
    variants: Sequence[Variant],
    *,
    seed: int = 0,
    response_s: float = 0.05,
    lead_s: float = 0.01,
    workers: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> Table:
    """The table of ``passes`` (in order) at every variant, on ``workers`` processes."""
    xs: list[FloatArray] = []
    es: list[FloatArray] = []
    labels: list[int] = []
    run_of: list[int] = []
    impacts: list[int] = []
    positions: list[float] = []
    amps: list[float] = []
    runs: list[dict[str, Any]] = []
    jobs = ((i, p, fc, tuple(variants), seed, response_s, lead_s) for i, p in enumerate(passes))
    n_workers = workers if workers is not None else (os.cpu_count() or 1)

    def take(result: tuple[list[dict[str, Any]], list[tuple[Any, ...]]]) -> None:
        pass_runs, rows = result
        base = len(runs)
        runs.extend(pass_runs)
        for k, f, ef, lab, imp, pos, amp in rows:
            xs.append(f)
            es.append(ef)
            labels.append(lab)
            run_of.append(base + k)
            impacts.append(imp)
            positions.append(pos)
            amps.append(amp)
        if progress is not None:
            progress(len(runs) // max(len(variants), 1))

    if n_workers <= 1:
        for job in jobs:
            take(_one_pass(job))
    else:
        with ProcessPoolExecutor(n_workers) as pool:
            for result in pool.map(_one_pass, jobs, chunksize=16):
                take(result)
    nf = fc.n_features
    meta = {
        "features": fc.to_dict(),
        "variants": [v.to_dict() for v in variants],
        "seed": seed,
        "response_s": response_s,
        "lead_s": lead_s,
    }
    return Table(
        np.vstack(xs) if xs else np.zeros((0, nf)),
        np.vstack(es) if es else np.zeros((0, nf)),
        np.asarray(labels, dtype=np.int64),
        np.asarray(run_of, dtype=np.int64),
        np.asarray(impacts, dtype=np.int64),
        np.asarray(positions, dtype=np.float64),
        np.asarray(amps, dtype=np.float64),
        runs,
        meta,
    )


def training_variants(rng: np.random.Generator, snrs: Sequence[float | None]) -> list[Variant]:
    """Training's variants: every SNR with a random sensor (gain, colour, spikes) each."""
    return [Variant(s, SensorNoise.draw(rng)) for s in snrs]


def white(snrs: Sequence[float | None]) -> list[Variant]:
    """Ideal sensors with white noise at each SNR (the paper's evaluation)."""
    return [Variant(s) for s in snrs]


def corpus_digest(directory: str | Path) -> str:
    """SHA-256 of a corpus's pass descriptions (every finished shard's scenarios and items, in
    order): what a cached table was built from."""
    d = Path(directory)
    try:
        manifest = json.loads((d / "manifest.json").read_text())
        names = sorted(n for n, e in manifest["shards"].items() if e.get("done"))
        h = hashlib.sha256(str(manifest.get("n_passes")).encode())
        for name in names:
            with np.load(d / name, allow_pickle=False) as z:
                h.update(str(z["passes_json"]).encode())
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{d}: not a readable corpus ({exc})") from None
    return h.hexdigest()


def from_corpus(
    directory: str | Path,
    fc: FeatureConfig,
    variants: Sequence[Variant],
    cache: str | Path | None = None,
    **kwargs: Any,
) -> Table:
    """:func:`build` over a corpus directory, cached in ``cache`` (.npz) when given: a cache of
    another corpus (its digest), features, variants or seed is rebuilt."""
    want = {
        "features": fc.to_dict(),
        "variants": [v.to_dict() for v in variants],
        "seed": kwargs.get("seed", 0),
        "corpus_sha256": corpus_digest(directory),
    }
    if cache is not None and Path(cache).exists():
        try:
            t = Table.load(cache)
            if all(json.dumps(t.meta.get(k)) == json.dumps(want[k]) for k in want):
                return t
        except ValueError:
            pass
    t = build(read_passes(directory), fc, variants, **kwargs)
    t.meta["corpus"] = str(directory)
    t.meta["corpus_sha256"] = want["corpus_sha256"]
    if cache is not None:
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        t.save(cache)
    return t
