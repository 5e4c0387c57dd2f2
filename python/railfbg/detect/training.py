"""Training a detector on simulated passes: rows, targets, class balance, the RBF fit.

Every pass is run through the very code the detector runs (``RowStream``), with white noise at
each of the configured SNRs (the paper's four and a nearly clean one), so a model never sees a
feature computed differently from how it will be computed on the car. Rows are chosen so that the
rare samples carry weight: every row with a defect target, every row within ``context_s`` of any
item (defect or track feature: the hard negatives), and a random share of the plain rows, capped
at ``max_rows`` overall (k-means and the Gram matrix then take seconds, not minutes).

The event detector's candidates are its rows; each candidate with an impact also gives its early
look's features (railfbg.detect.candidates), and a second network of the same design is fitted
to those with the same labels: the early network, which calls a break 20 ms after the impact.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg.detect.backend import RowStream
from railfbg.detect.candidates import Candidate, CandidateStream
from railfbg.detect.config import FeatureConfig
from railfbg.detect.corpus import Pass
from railfbg.detect.dataset import PAPER_SNRS, add_noise, targets
from railfbg.detect.detector import Detector
from railfbg.detect.events import EventRule
from railfbg.detect.features import ScaleStream
from railfbg.detect.rbf import RBFNetwork

FloatArray = npt.NDArray[np.float64]
G = 9.80665


def default_features() -> FeatureConfig:
    """The shipped detector's inputs: candidate events and their features, in g."""
    return FeatureConfig(kind="event", input_scale=1.0 / G)


@dataclass(frozen=True)
class TrainConfig:
    """What :func:`train` does. SNRs are power ratios (railfbg.detect.dataset); None = no noise."""

    features: FeatureConfig = field(default_factory=default_features)
    rule: EventRule = field(default_factory=EventRule)
    snrs: tuple[float | None, ...] = (None, 1000.0, *PAPER_SNRS)
    n_hidden: int = 100
    p_nearest: int = 2
    ridge: float = 1e-6
    seed: int = 0
    balance: bool = True
    response_s: float = 0.05
    lead_s: float = 0.01
    context_s: float = 0.25
    plain_share: float = 0.05
    max_rows: int = 300_000
    early: bool = True
    """Also fit the early network (event features only)."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def pass_rows(
    p: Pass, fc: FeatureConfig, snr: float | None, rng: np.random.Generator
) -> FloatArray:
    """The network's input rows float64[n, features] for a pass at ``snr``."""
    if p.fs != fc.fs:
        raise ValueError(f"pass sampled at {p.fs} Hz, the features want {fc.fs} Hz")
    noisy = add_noise(p.accel - p.accel.mean(), snr, rng) * fc.input_scale
    stream = RowStream(fc)
    n = noisy.size
    speed = np.full(n, p.speed)

    def lookup(first: int, m: int) -> FloatArray:
        return speed[first : first + m]

    return np.vstack([stream.process(noisy, lookup), stream.flush(lookup)])


def pass_candidates(
    p: Pass, fc: FeatureConfig, snr: float | None, rng: np.random.Generator
) -> list[Candidate]:
    """The candidate events (and their feature vectors) the detector finds in a pass at ``snr``."""
    if p.fs != fc.fs:
        raise ValueError(f"pass sampled at {p.fs} Hz, the features want {fc.fs} Hz")
    noisy = add_noise(p.accel - p.accel.mean(), snr, rng) * fc.input_scale
    scales = ScaleStream(fc.wavelet, fc.levels)
    cands = CandidateStream(fc.levels, fc.fs, fc.candidates)
    out = cands.process(scales.process(noisy)[1])
    items = out + cands.process(scales.flush()[1]) + cands.flush()
    return [c for c in items if isinstance(c, Candidate)]


def _near_items(p: Pass, context_s: float) -> npt.NDArray[np.bool_]:
    near = np.zeros(p.x.size, dtype=bool)
    pad = context_s * p.speed
    for item in p.items:
        near |= (p.x >= item["start"] - pad) & (p.x <= item["end"] + pad)
    return near


@dataclass(frozen=True)
class Rows:
    """Training inputs ``x``, targets ``y`` and, for event features, each row's early-look
    features (``early``, NaN rows where the candidate had no impact)."""

    x: FloatArray
    y: FloatArray
    early: FloatArray | None
    manifest: dict[str, Any]


def select_rows(
    passes: Iterable[Pass],
    config: TrainConfig,
    progress: Callable[[int], None] | None = None,
) -> Rows:
    """Training inputs, targets and a manifest (passes, rows per class, the corpus hash)."""
    rng = np.random.default_rng(config.seed)
    xs: list[FloatArray] = []
    ys: list[FloatArray] = []
    es: list[FloatArray] = []
    nan_row = np.full(config.features.n_features, np.nan)
    digest = hashlib.sha256()
    n_pass = 0
    for p in passes:
        digest.update(json.dumps(p.scenario, sort_keys=True).encode())
        # An impact shows a few ms before the wheel reaches the defect (the anti-alias filter
        # and the wheel's envelope over the edge).
        y = targets(p, config.response_s, lead_s=config.lead_s)
        if config.features.kind == "event":
            for snr in config.snrs:
                for c in pass_candidates(p, config.features, snr, rng):
                    xs.append(c.features[None, :])
                    ys.append(np.array([y[c.start : c.end].max()]))
                    ef = c.early_features
                    es.append((nan_row if ef is None else ef)[None, :])
            n_pass += 1
            if progress is not None:
                progress(n_pass)
            continue
        keep = (y > 0) | _near_items(p, config.context_s)
        for snr in config.snrs:
            rows = pass_rows(p, config.features, snr, rng)
            pick = keep | (rng.random(y.size) < config.plain_share)
            xs.append(rows[pick])
            ys.append(y[pick])
        n_pass += 1
        if progress is not None:
            progress(n_pass)
    if not xs:
        raise ValueError("no training passes")
    x = np.vstack(xs)
    yy = np.concatenate(ys)
    early = np.vstack(es) if es else None
    if x.shape[0] > config.max_rows:
        # Keep every defect row if possible; thin the rest uniformly.
        pos = np.flatnonzero(yy > 0)
        neg = np.flatnonzero(yy == 0)
        n_pos = min(pos.size, config.max_rows // 2)
        idx = np.concatenate(
            [
                rng.choice(pos, n_pos, replace=False),
                rng.choice(neg, min(neg.size, config.max_rows - n_pos), replace=False),
            ]
        )
        x, yy = x[np.sort(idx)], yy[np.sort(idx)]
        early = None if early is None else early[np.sort(idx)]
    level = yy
    if config.features.kind == "event":
        # One output per class (none, crack, break), one-hot: a classifier, not a level.
        yy = np.stack([yy == 0, (yy > 0) & (yy < 1), yy >= 1], axis=1).astype(np.float64)
    manifest = {
        "passes": n_pass,
        "rows": int(x.shape[0]),
        "rows_crack": int(np.sum((level > 0) & (level < 1))),
        "rows_break": int(np.sum(level >= 1)),
        "corpus_sha256": digest.hexdigest(),
    }
    return Rows(x, yy, early, manifest)


def train(
    passes: Iterable[Pass],
    config: TrainConfig | None = None,
    progress: Callable[[int], None] | None = None,
) -> Detector:
    """A detector trained on ``passes``; reproducible from ``config.seed`` and the passes."""
    cfg = config or TrainConfig()
    t0 = time.perf_counter()
    rows = select_rows(passes, cfg, progress)
    manifest = rows.manifest

    def fit(x: FloatArray, y: FloatArray) -> RBFNetwork:
        return RBFNetwork.fit(
            x,
            y,
            n_hidden=cfg.n_hidden,
            p_nearest=cfg.p_nearest,
            ridge=cfg.ridge,
            seed=cfg.seed,
            balance=cfg.balance,
        )

    net = fit(rows.x, rows.y)
    early = None
    if cfg.early and rows.early is not None:
        has = np.all(np.isfinite(rows.early), axis=1)
        # Every class must be there for a per-class fit (a tiny corpus may lack one).
        if has.any() and np.all(rows.y[has].sum(axis=0) > 0):
            early = fit(rows.early[has], rows.y[has])
            manifest["rows_early"] = int(has.sum())
    manifest["seconds"] = round(time.perf_counter() - t0, 1)
    manifest["config"] = {k: v for k, v in cfg.to_dict().items() if k not in ("features", "rule")}
    return Detector(net, cfg.features, cfg.rule, manifest, early)
