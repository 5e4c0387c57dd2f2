"""Training a detector on simulated passes: rows, targets, class balance, the RBF fit.

Every pass is run through the very code the detector runs, so a model never sees a feature
computed differently from how it will be computed on the car.

The event detector (the shipped one) trains from a candidate table (railfbg.detect.table: every
pass at every noise variant, each read by a random sensor): the networks are fitted on the
passes not held back, then calibrated and given operating points on those held back
(:func:`train_table`). Each candidate with an impact also gives its early look's features, and
a second network of the same design, the early network, is fitted to those with the same
labels: it calls a break 20 ms after the impact.

The paper's per-sample detector trains on rows (``RowStream``, :func:`select_rows`) chosen so
that the rare samples carry weight: every row with a defect target, every row within
``context_s`` of any item (the hard negatives), and a random share of the plain rows, capped at
``max_rows`` overall.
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
from railfbg.detect.calibrate import (
    VIGILANT_BUDGET,
    AlarmBudget,
    choose_point,
    finite_rows,
    fit_calibration,
    plain_rate,
    zones,
)
from railfbg.detect.candidates import CandidateConfig
from railfbg.detect.classes import Decision, OperatingPoint
from railfbg.detect.config import FeatureConfig
from railfbg.detect.corpus import Pass
from railfbg.detect.dataset import PAPER_SNRS, add_noise, targets
from railfbg.detect.detector import Detector
from railfbg.detect.events import EventRule
from railfbg.detect.noise import NoiseConfig
from railfbg.detect.rbf import Committee, RBFNetwork
from railfbg.detect.rbf_descent import Descent
from railfbg.detect.table import Table, Variant, build, training_variants, white

FloatArray = npt.NDArray[np.float64]
G = 9.80665


SHIPPED_COARSE_RATIO = 0.0316
"""The shipped detector's floor on the finer scales' running level, relative to the coarsest's
(railfbg.detect.noise.NoiseConfig.coarse_ratio: 30 dB, the finest scale's noise at SNR 1000)."""


def default_features() -> FeatureConfig:
    """The shipped detector's inputs: candidate events and their features, in g."""
    candidates = CandidateConfig(noise=NoiseConfig(coarse_ratio=SHIPPED_COARSE_RATIO))
    return FeatureConfig(kind="event", input_scale=1.0 / G, candidates=candidates)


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
    metric: str = "standard"
    """The RBF networks' input metric (railfbg.detect.rbf.RBFNetwork.fit)."""
    members: int = 1
    """Networks per committee (bagged RBFs that vote; 1: a single network)."""
    member_rows: int = 40_000
    """Rows each committee member is fitted on (a bootstrap resample)."""
    descent: Descent = field(default_factory=Descent)
    """End-to-end training of each network after its classical fit (event features;
    railfbg.detect.rbf_descent); ``Descent()`` has no epochs: the classical fit alone."""
    response_s: float = 0.05
    lead_s: float = 0.01
    context_s: float = 0.25
    plain_share: float = 0.05
    max_rows: int = 300_000
    early: bool = True
    """Also fit the early network (event features only)."""
    sensors: bool = True
    """Event features: each pass's variants read by a random sensor (gain +-20 %, coloured
    noise, spikes: railfbg.detect.dataset.SensorNoise) rather than an ideal one."""
    calibration_share: float = 0.2
    """Event features: the share of passes held back from the networks to fit the calibration
    and choose the operating points on (0: uncalibrated argmax)."""
    budget: AlarmBudget = field(default_factory=AlarmBudget)
    """The false-alarm rates the operating points are chosen for."""
    vigilant_budget: AlarmBudget | None = VIGILANT_BUDGET
    """The budget the vigilant point (used with a track map: railfbg.detect.memory) is chosen
    for; None: the model has no vigilant point."""
    vigilant_spike_free: bool = True
    """Choose the vigilant point on the calibration runs read by sensors without single-sample
    spikes. The vigilant point serves the car, whose interrogator cannot make them: a glitch
    of a microsecond at 1 MS/s reaches the 1 kHz signal divided by about a thousand, and a
    sample out of range is flagged invalid, not passed on. Spikes of 3-30 signal deviations
    at 1 kHz (third-party loggers) would otherwise set the vigilant point alone: they are half
    of the calibration passes' plain-track candidates and most of those scored highest. The
    point's plain-track rate on the spiky runs is written beside it in the manifest."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def variants(self) -> list[Variant]:
        """The noise variants every training pass is run at."""
        if not self.sensors:
            return white(self.snrs)
        return training_variants(np.random.default_rng([self.seed, 77]), self.snrs)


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


def _near_items(p: Pass, context_s: float) -> npt.NDArray[np.bool_]:
    near = np.zeros(p.x.size, dtype=bool)
    pad = context_s * p.speed
    for item in p.items:
        near |= (p.x >= item["start"] - pad) & (p.x <= item["end"] + pad)
    return near


@dataclass(frozen=True)
class Rows:
    """The paper's per-sample training inputs ``x`` and targets ``y`` (0, 0.7, 1.0)."""

    x: FloatArray
    y: FloatArray
    manifest: dict[str, Any]


def select_rows(
    passes: Iterable[Pass],
    config: TrainConfig,
    progress: Callable[[int], None] | None = None,
) -> Rows:
    """The paper's per-sample training inputs, targets and a manifest (passes, rows per class,
    the corpus hash). Event features go through a candidate table instead (:func:`train`)."""
    if config.features.kind != "paper":
        raise ValueError(
            "select_rows makes the paper's per-sample rows: event features are "
            "trained through a candidate table (train, train_table)"
        )
    rng = np.random.default_rng(config.seed)
    xs: list[FloatArray] = []
    ys: list[FloatArray] = []
    digest = hashlib.sha256()
    n_pass = 0
    for p in passes:
        digest.update(json.dumps(p.scenario, sort_keys=True).encode())
        # An impact shows a few ms before the wheel reaches the defect (the anti-alias filter
        # and the wheel's envelope over the edge).
        y = targets(p, config.response_s, lead_s=config.lead_s)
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
    manifest = {
        "passes": n_pass,
        "rows": int(x.shape[0]),
        "rows_crack": int(np.sum((yy > 0) & (yy < 1))),
        "rows_break": int(np.sum(yy >= 1)),
        "corpus_sha256": digest.hexdigest(),
    }
    return Rows(x, yy, manifest)


def train(
    passes: Iterable[Pass],
    config: TrainConfig | None = None,
    progress: Callable[[int], None] | None = None,
    workers: int | None = 1,
) -> Detector:
    """A detector trained on ``passes``; reproducible from ``config.seed`` and the passes.
    Event features go through a candidate table (railfbg.detect.table, built on ``workers``
    processes) and :func:`train_table`; the paper's per-sample rows through :func:`select_rows`."""
    cfg = config or TrainConfig()
    if cfg.features.kind == "event":
        t0 = time.perf_counter()
        ps = list(passes)
        table = build(
            ps,
            cfg.features,
            cfg.variants(),
            seed=cfg.seed,
            response_s=cfg.response_s,
            lead_s=cfg.lead_s,
            workers=workers,
            progress=progress,
        )
        digest = hashlib.sha256()
        for p in ps:
            digest.update(json.dumps(p.scenario, sort_keys=True).encode())
        det = train_table(table, cfg)
        det.meta["corpus_sha256"] = digest.hexdigest()
        det.meta["seconds"] = round(time.perf_counter() - t0, 1)
        return det
    t0 = time.perf_counter()
    rows = select_rows(passes, cfg, progress)
    manifest = rows.manifest
    net = _fit(rows.x, rows.y, cfg)
    manifest["seconds"] = round(time.perf_counter() - t0, 1)
    manifest["config"] = _config_meta(cfg)
    return Detector(net, cfg.features, cfg.rule, manifest)


def _fit(x: FloatArray, y: FloatArray, cfg: TrainConfig) -> RBFNetwork | Committee:
    kw: dict[str, Any] = {
        "n_hidden": cfg.n_hidden,
        "p_nearest": cfg.p_nearest,
        "ridge": cfg.ridge,
        "balance": cfg.balance,
        "metric": cfg.metric,
    }
    if cfg.descent.epochs > 0:
        kw["descent"] = cfg.descent
    if cfg.members > 1:
        return Committee.fit(x, y, members=cfg.members, seed=cfg.seed, rows=cfg.member_rows, **kw)
    return RBFNetwork.fit(x, y, seed=cfg.seed, **kw)


def _config_meta(cfg: TrainConfig) -> dict[str, Any]:
    return {k: v for k, v in cfg.to_dict().items() if k not in ("features", "rule")}


def calibration_passes(passes: npt.ArrayLike, share: float, seed: int) -> npt.NDArray[np.bool_]:
    """Which pass indices are held back for calibration (a seeded share of them)."""
    pa = np.asarray(passes, dtype=np.int64)
    if share <= 0:
        return np.zeros(pa.size, dtype=bool)
    u = np.array([np.random.default_rng([seed, 91, int(p)]).random() for p in pa])
    return u < share


def _spiky_runs(table: Table) -> npt.NDArray[np.bool_]:
    """Runs of ``table`` read by a sensor with spikes (its variant's ``spikes_per_s`` > 0)."""
    variants = table.meta.get("variants", [])
    return np.array(
        [
            bool(variants[r["variant"]].get("spikes_per_s"))
            if r["variant"] < len(variants)
            else False
            for r in table.runs
        ],
        dtype=bool,
    )


def _vigilant_point(
    cal: Table, pc: FloatArray, cfg: TrainConfig, default: OperatingPoint
) -> tuple[OperatingPoint, dict[str, Any]]:
    """The vigilant point on the calibration table ``cal`` (calibrated probabilities ``pc``):
    on its spike-free runs when ``cfg.vigilant_spike_free`` (and there are some), never
    stricter than the ``default`` point, with the plain-track rates it gives there and on the
    spiky runs."""
    assert cfg.vigilant_budget is not None
    spiky = _spiky_runs(cal)
    split = cfg.vigilant_spike_free and bool(spiky.any()) and not bool(spiky.all())
    quiet = cal.select_mask(~spiky) if split else cal
    rows = ~spiky[cal.run] if split else np.ones(cal.run.size, dtype=bool)
    zq = zones(quiet)
    point, reached = choose_point(pc[rows], zq, cfg.vigilant_budget)
    point = OperatingPoint(
        break_min=min(point.break_min, default.break_min),
        crack_min=min(point.crack_min, default.crack_min),
    )
    reached["sensors"] = "without spikes" if split else "all"
    reached["plain_per_100km"] = round(plain_rate(pc[rows], zq, point), 2)
    if split:
        loud = cal.select_mask(spiky)
        reached["spiky_plain_per_100km"] = round(plain_rate(pc[~rows], zones(loud), point), 2)
    return point, reached


def train_table(table: Table, config: TrainConfig | None = None) -> Detector:
    """An event detector from a candidate table: both networks fitted on the passes not held
    back, the calibrations and operating points (for ``config.budget``) on those held back,
    where the final decision's alarms are counted as the back end makes them (a wheel flat's
    series set aside: railfbg.detect.flats; the early look does not wait for it). Class
    targets are one-hot (none, crack, break)."""
    cfg = config or TrainConfig()
    if table.x.shape[0] == 0:
        raise ValueError("no training candidates")
    pass_of_run = np.array([r["pass"] for r in table.runs], dtype=np.int64)
    held_run = calibration_passes(pass_of_run, cfg.calibration_share, cfg.seed)
    held = held_run[table.run]
    fit_rows = ~held
    rng = np.random.default_rng(cfg.seed)
    idx = np.flatnonzero(fit_rows)
    if idx.size > cfg.max_rows:
        idx = np.sort(rng.choice(idx, cfg.max_rows, replace=False))
    onehot = np.eye(3)[table.label]
    counts = np.bincount(table.label[idx], minlength=3)
    if np.any(counts == 0):
        raise ValueError(f"every class needs training candidates (none, crack, break: {counts})")
    net = _fit(table.x[idx], onehot[idx], cfg)
    early = None
    has = finite_rows(table.early)
    eidx = idx[has[idx]]
    if cfg.early and eidx.size and np.all(np.bincount(table.label[eidx], minlength=3) > 0):
        early = _fit(table.early[eidx], onehot[eidx], cfg)
    manifest: dict[str, Any] = {
        "passes": int(np.unique(pass_of_run).size),
        "runs": len(table.runs),
        "rows": int(idx.size),
        "rows_crack": int(counts[1]),
        "rows_break": int(counts[2]),
        "variants": table.meta.get("variants", []),
    }
    decision, early_decision = Decision(), Decision()
    if held.any():
        cal = table.select_mask(held_run)
        z = zones(cal)
        y = net.predict(cal.x)
        c = fit_calibration(y, cal.label)
        pc = c.probabilities(y)
        # The rows that end a wheel flat's series are never called (the back end sets their
        # defect calls aside): they spend none of the budget.
        pc[cal.flat_series()] = (1.0, 0.0, 0.0)
        point, reached = choose_point(pc, z, cfg.budget)
        vigilant = None
        if cfg.vigilant_budget is not None:
            vigilant, reached["vigilant"] = _vigilant_point(cal, pc, cfg, point)
        decision = Decision(c, point, vigilant)
        manifest["calibration"] = {
            "passes": int(np.unique([r["pass"] for r in cal.runs]).size),
            "rows": int(cal.x.shape[0]),
            "final": reached,
        }
        if early is not None:
            ok = finite_rows(cal.early)
            if ok.any() and np.all(np.bincount(cal.label[ok], minlength=3) > 0):
                ye = early.predict(cal.early[ok])
                ce = fit_calibration(ye, cal.label[ok])
                pe = np.zeros((cal.x.shape[0], 3))
                pe[ok] = ce.probabilities(ye)
                pe[~ok, 0] = 1.0
                epoint, ereached = choose_point(pe, z, cfg.budget)
                early_decision = Decision(ce, epoint)
                manifest["calibration"]["early"] = ereached
    if early is not None:
        manifest["rows_early"] = int(eidx.size)
    manifest["config"] = _config_meta(cfg)
    return Detector(net, cfg.features, cfg.rule, manifest, early, decision, early_decision)
