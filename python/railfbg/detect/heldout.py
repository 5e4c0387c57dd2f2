"""Evaluation on physics held out from training, from candidate tables.

A detector trained on one simulator's defaults learns that simulator. Here the training corpus
spans the physics (railfbg.detect.corpus, domain randomisation), and each *fold* holds one
region of it out: a rail section, the stiffest supports, empty cars, a bogie type. For a fold
the detector is trained (networks, calibration, operating points) only on training passes
outside the region and judged only on test passes inside it: physics it never saw, at speeds,
seeds and sizes it never saw either. The in-distribution figures (trained on everything, judged
on every test pass) are reported beside them.

Judging works on the test corpus's candidate table (railfbg.detect.table): a detector's events
on a run are its candidates that it calls a defect, matched to the pass's items as
railfbg.detect.evaluate does for streamed events (the same :func:`match`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg.detect.calibrate import brier, finite_rows, reliability
from railfbg.detect.classes import CLASSES
from railfbg.detect.detector import Detector
from railfbg.detect.evaluate import Outcome, match
from railfbg.detect.table import Table
from railfbg.detect.training import TrainConfig, train_table

FloatArray = npt.NDArray[np.float64]
Tags = Mapping[str, Any]


@dataclass(frozen=True)
class Fold:
    """A region of the physics: ``holds(tags)`` is true for the passes inside it."""

    name: str
    holds: Callable[[Tags], bool]
    what: str


FOLDS: tuple[Fold, ...] = (
    Fold("rail 136RE", lambda t: t.get("rail") == "136RE", "the heaviest rail, never trained on"),
    Fold(
        "stiff supports",
        lambda t: float(t.get("stiffness", 1.0)) >= 1.5,
        "pad and ballast x1.5-2.5 (geometric mean); trained on x0.4-1.5",
    ),
    Fold("empty cars", lambda t: float(t.get("load", 1.0)) < 0.2, "load under 20 %"),
    Fold("primary bogie", lambda t: t.get("bogie") == "primary", "a primary-suspended bogie"),
)


def outcomes(det: Detector, table: Table, radius_m: float = 3.0) -> list[Outcome]:
    """Every run of ``table`` judged with ``det``'s decisions on its candidates (final events,
    and the early ones when the detector has an early network)."""
    kind, score = final_calls(det, table)
    ekind, escore = _early(det, table)
    variants = table.meta.get("variants", [])
    out = []
    for run, rows in zip(table.runs, table.run_rows(), strict=True):
        v = variants[run["variant"]] if run["variant"] < len(variants) else {}
        snr = v.get("snr")
        snr_v = float("inf") if snr is None else float(snr)
        judge = functools.partial(_judge, run, snr_v, table.position, radius_m)
        called = rows[kind[rows] > 0]
        o = judge(called, [CLASSES[k] for k in kind[called]], score[called])
        if ekind is not None and escore is not None:
            ec = rows[ekind[rows] > 0]
            eo = judge(ec, ["break"] * ec.size, escore[ec])
            o = dataclasses.replace(
                o,
                early_predicted=eo.predicted,
                early_feature_alarm=eo.feature_alarm,
                early_plain_alarms=eo.plain_alarms,
            )
        out.append(dataclasses.replace(o, variant=_variant_name(v)))
    return out


def _judge(
    run: Mapping[str, Any],
    snr: float,
    position: FloatArray,
    radius_m: float,
    called: npt.NDArray[np.int64],
    kinds: list[str],
    sc: FloatArray,
) -> Outcome:
    return match(
        run["items"],
        run["x0"],
        run["x1"],
        position[called],
        kinds,
        sc,
        index=int(run["pass"]),
        snr=snr,
        speed=float(run["speed"]),
        radius_m=radius_m,
    )


def _variant_name(v: Mapping[str, Any]) -> str:
    if not v or (v.get("gain") == 1.0 and v.get("colour") == "white" and not v.get("spikes_per_s")):
        return "white"
    return "sensor"


def final_calls(det: Detector, table: Table) -> tuple[npt.NDArray[np.int64], FloatArray]:
    """Class indices and scores of ``det``'s final decisions on every candidate of ``table``,
    as its back end makes them: the operating point, then the defect calls that end a wheel
    flat's series set aside (railfbg.detect.flats; each run's candidates in the order they
    closed)."""
    if table.x.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    y = det.network.predict(table.x)
    kind, score = det.decision.classify(y)
    aside = table.flat_series() & (kind > 0)
    if aside.any():
        kind[aside] = 0
        score[aside] = det.decision.none_scores(y[aside])
    return kind, score


def _early(det: Detector, table: Table) -> tuple[npt.NDArray[np.int64] | None, FloatArray | None]:
    if det.early_network is None:
        return None, None
    kind = np.zeros(table.x.shape[0], dtype=np.int64)
    score = np.zeros(table.x.shape[0])
    ok = finite_rows(table.early)
    if ok.any():
        k, s = det.early_decision.classify(det.early_network.predict(table.early[ok]))
        kind[ok] = np.where(k == 2, 2, 0)
        score[ok] = s
    return kind, score


def scores(det: Detector, table: Table) -> dict[str, Any]:
    """Brier score (calibrated, and of the raw argmax) and reliability curves (break, crack) of
    the calibrated probabilities of a table's candidates against their labels; empty without a
    calibration or candidates."""
    if table.x.shape[0] == 0 or det.decision.calibration is None:
        return {}
    y = det.network.predict(table.x)
    p = det.decision.calibration.probabilities(y)
    return {
        "brier": brier(p, table.label),
        "brier_raw_argmax": brier(np.eye(3)[np.argmax(y, axis=1)], table.label),
        "reliability_break": reliability(p[:, 2], table.label == 2),
        "reliability_crack": reliability(p[:, 1], table.label == 1),
        "candidates": int(p.shape[0]),
    }


def fold_tables(train: Table, test: Table, fold: Fold) -> tuple[Table, Table]:
    """The training runs outside ``fold`` and the test runs inside it."""
    return (
        train.select_runs(lambda r: not fold.holds(r.get("tags", {}))),
        test.select_runs(lambda r: fold.holds(r.get("tags", {}))),
    )


def run_folds(
    train: Table,
    test: Table,
    config: TrainConfig,
    folds: tuple[Fold, ...] = FOLDS,
    progress: Callable[[str], None] | None = None,
) -> dict[str, tuple[list[Outcome], dict[str, Any], dict[str, Any]]]:
    """Per fold: the held-out outcomes, the calibration scores there, and the trained model's
    operating point and calibration figures."""
    out = {}
    for fold in folds:
        if progress is not None:
            progress(fold.name)
        tr, te = fold_tables(train, test, fold)
        if not te.runs or not tr.runs:
            continue
        det = train_table(tr, config)
        out[fold.name] = (outcomes(det, te), scores(det, te), det.meta.get("calibration", {}))
    return out
