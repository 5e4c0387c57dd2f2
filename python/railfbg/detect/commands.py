"""``railfbg corpus``, ``calibrate-thresholds``, ``train``, ``evaluate`` and ``model-info``."""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

SHIPPED_DESCENT_EPOCHS = 30
"""The shipped model's epochs of end-to-end training per network (tools/train_default_model)."""


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the detection commands to the ``railfbg`` parser."""
    h = sub.add_parser(
        "evaluate-heldout",
        help="evaluate on physics held out from training (folds by rail, supports, load, "
        "bogie); Markdown + PNG report",
        description=(
            "Build (or reuse) the candidate tables of a randomised training and test corpus, "
            "judge the model (default: train one on the whole training corpus) on every test "
            "pass, then for each fold train without a region of the physics and judge on the "
            "test passes inside it (railfbg.detect.heldout). Writes report.md and plots."
        ),
    )
    h.add_argument("--train", type=Path, required=True, help="training corpus (randomised)")
    h.add_argument("--test", type=Path, required=True, help="test corpus (randomised)")
    h.add_argument("--model", type=Path, default=None, help="model .npz (default: train one)")
    h.add_argument("-o", "--output", type=Path, required=True, help="report directory")
    h.add_argument("--tables", type=Path, default=Path("out/tables"), help="table cache dir")
    h.add_argument("--snr", type=str, default="100,30,10,6,3", help="white-noise SNRs")
    h.add_argument("--hidden", type=int, default=300, help="Gaussian units (default 300)")
    h.add_argument("--members", type=int, default=5, help="networks per committee (default 5)")
    h.add_argument("--p-nearest", type=int, default=20, help="width rule (default 20)")
    h.add_argument(
        "--descent-epochs",
        type=int,
        default=SHIPPED_DESCENT_EPOCHS,
        help=f"epochs of end-to-end training per network (default {SHIPPED_DESCENT_EPOCHS})",
    )
    h.add_argument("--seed", type=int, default=0)
    h.add_argument("-j", "--workers", type=int, default=None, help="processes (default: cores)")
    h.set_defaults(handler=_evaluate_heldout)

    c = sub.add_parser(
        "corpus",
        help="simulate a training or test corpus of labelled passes",
        description=(
            "Simulate N two-second passes (defects, track features and plain track over random "
            "profiles; railfbg.detect.corpus) into a sweep directory. 'train' uses speeds on a "
            "5 m/s grid, 'test' speeds between them and other seeds. Resumable."
        ),
    )
    c.add_argument("-o", "--output", type=Path, required=True, help="output directory")
    c.add_argument("-n", "--passes", type=int, default=1200, help="passes (default 1200)")
    c.add_argument("--split", choices=("train", "test"), default="train")
    c.add_argument("--seed", type=int, default=1, help="corpus seed (default 1)")
    c.add_argument(
        "--physics",
        choices=("randomised", "presets"),
        default="randomised",
        help="randomised (default: every pass draws its rail, supports, sleepers, wheel, load "
        "and suspension; speeds 3-45 m/s) or presets (the two freight presets, speed grid)",
    )
    c.add_argument("-j", "--workers", type=int, default=None, help="processes (default: cores)")
    c.set_defaults(handler=_corpus)

    t = sub.add_parser(
        "calibrate-thresholds",
        help="per-scale thresholds per speed band from defect-free running",
        description=(
            "Fit T_j = k * MAD(d_j)/0.6745 per speed band from the defect-free passes of the "
            "given corpora (sweep directories) and write them as JSON."
        ),
    )
    t.add_argument("corpus", type=Path, nargs="+", help="sweep directories")
    t.add_argument("-o", "--output", type=Path, required=True, help="output .json")
    t.add_argument("--snr", type=float, default=None, help="add white noise (simulated data)")
    t.add_argument(
        "--k", type=float, default=None, help="multiple of sigma (default sqrt(2 ln fs))"
    )
    t.add_argument(
        "--edges-mps", type=str, default=None, help="band edges in m/s, e.g. 0,10,20,30,150"
    )
    t.add_argument("--edges", dest="edges_mps", help=argparse.SUPPRESS)
    t.set_defaults(handler=_calibrate)

    tr = sub.add_parser(
        "train",
        help="train a detector on simulated corpora",
        description="Train the RBF detector on one or more corpora and save it (.npz).",
    )
    tr.add_argument("corpus", type=Path, nargs="+", help="sweep directories")
    tr.add_argument("-o", "--output", type=Path, required=True, help="output model .npz")
    tr.add_argument(
        "--features",
        choices=("event", "paper"),
        default="event",
        help="event (default: candidate events, one vector each), paper (the paper's inputs "
        "per sample)",
    )
    tr.add_argument("--thresholds", type=Path, default=None, help="bands JSON (paper features)")
    tr.add_argument("--hidden", type=int, default=100, help="Gaussian units (default 100)")
    tr.add_argument("--members", type=int, default=1, help="bagged networks that vote (default 1)")
    tr.add_argument(
        "--p-nearest", type=int, default=2, help="centres in each width's rms (default 2)"
    )
    tr.add_argument(
        "--descent-epochs",
        type=int,
        default=0,
        help="epochs of end-to-end training of every network after its classical fit "
        "(event features; default 0: none)",
    )
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument(
        "--calibration-share",
        type=float,
        default=0.2,
        help="share of passes held back to calibrate the scores and choose the operating "
        "points (default 0.2; 0: raw argmax, no calibration)",
    )
    tr.add_argument(
        "--table",
        type=Path,
        default=None,
        help="cache the candidate table here (.npz): a rerun with the same corpus, features "
        "and seed reuses it",
    )
    tr.add_argument("-j", "--workers", type=int, default=None, help="processes (default: cores)")
    tr.set_defaults(handler=_train)

    ev = sub.add_parser(
        "evaluate",
        help="evaluate detectors against the baselines on a test corpus; Markdown + PNG report",
        description=(
            "Run each model (default: the shipped one) and the two baselines (a fixed "
            "acceleration threshold and thresholds without the network, both calibrated on "
            "the training corpus) on every test pass at every SNR, and write report.md and "
            "plots."
        ),
    )
    ev.add_argument("--test", type=Path, required=True, help="test corpus (sweep directory)")
    ev.add_argument("--train", type=Path, required=True, help="training corpus (baselines)")
    ev.add_argument("--model", type=Path, action="append", default=None, help="model .npz")
    ev.add_argument("-o", "--output", type=Path, required=True, help="report directory")
    ev.add_argument("--snr", type=str, default="100,30,10,5,3", help="SNRs (power ratios)")
    ev.add_argument("--limit", type=int, default=None, help="use only the first N test passes")
    ev.set_defaults(handler=_evaluate)

    mi = sub.add_parser("model-info", help="print a detector file's metadata (JSON)")
    mi.add_argument("model", type=Path, nargs="?", default=None, help="model (default: shipped)")
    mi.set_defaults(handler=_model_info)


def _floats(text: str, what: str) -> list[float]:
    from railfbg.errors import UsageError

    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{what}: not a comma-separated list of numbers: {text!r}") from None


def _passes(dirs: list[Path]) -> list[Any]:
    from railfbg.detect.corpus import read_passes
    from railfbg.errors import CommandError

    out = []
    for d in dirs:
        try:
            out += list(read_passes(d))
        except ValueError as exc:
            raise CommandError(str(exc)) from None
    if not out:
        raise CommandError(f"no passes in {', '.join(map(str, dirs))}")
    return out


def _corpus(args: argparse.Namespace) -> int:
    from railfbg.detect.corpus import passes
    from railfbg.errors import UsageError
    from railfbg.sim.sweep import Sweep, run_sweep, summary

    if args.passes < 1 or (args.workers is not None and args.workers < 1):
        raise UsageError("--passes and --workers must be >= 1")
    sweep = Sweep(
        passes(args.passes, args.seed, split=args.split, physics=args.physics),
        passes_per_shard=20,
    )
    manifest = run_sweep(sweep, args.output, workers=args.workers)
    print(f"{args.output}: {len(sweep.passes)} passes in {manifest['seconds']:.0f} s")
    if manifest["n_failed"]:
        # The corpus is usable without them (read_passes skips failed passes), but incomplete:
        # say so and exit 1; running the command again retries only the failures.
        print(summary(manifest, args.output))
        return 1
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from railfbg.detect.thresholds import DEFAULT_EDGES, calibrate
    from railfbg.detect.training import default_features
    from railfbg.errors import CommandError
    from railfbg.progress import bar

    edges = _floats(args.edges_mps, "--edges-mps") if args.edges_mps else list(DEFAULT_EDGES)
    passes = _passes(args.corpus)
    show = bar(len(passes))

    def counted() -> Iterator[Any]:
        for i, p in enumerate(passes, 1):
            yield p
            show(i)

    try:
        bands, report = calibrate(
            counted(), default_features(), edges=edges, k=args.k, snr=args.snr
        )
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    from dataclasses import asdict

    args.output.write_text(json.dumps({"bands": asdict(bands), "report": report}, indent=1))
    print(f"{args.output}: thresholds for {len(bands.thresholds)} speed bands (g)")
    for lo, hi, row in zip(bands.edges[:-1], bands.edges[1:], bands.thresholds, strict=True):
        print(f"  {lo:5.1f}-{hi:5.1f} m/s: " + " ".join(f"{t:.4f}" for t in row))
    return 0


def _train(args: argparse.Namespace) -> int:
    import time
    from dataclasses import replace

    from railfbg.detect.config import ThresholdBands
    from railfbg.detect.provenance import environment
    from railfbg.detect.rbf_descent import Descent
    from railfbg.detect.training import TrainConfig, default_features, train
    from railfbg.errors import CommandError, UsageError
    from railfbg.progress import bar

    fc = replace(default_features(), kind=args.features)
    if args.thresholds is not None:
        try:
            bands = ThresholdBands.from_dict(json.loads(args.thresholds.read_text())["bands"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CommandError(f"{args.thresholds}: not a thresholds file ({exc})") from None
        fc = replace(fc, bands=bands)
    if not 0.0 <= args.calibration_share < 1.0:
        raise UsageError(f"--calibration-share must be in [0, 1), not {args.calibration_share}")
    if args.descent_epochs < 0:
        raise UsageError(f"--descent-epochs must be >= 0, not {args.descent_epochs}")
    t0 = time.perf_counter()
    try:
        cfg = TrainConfig(
            features=fc,
            n_hidden=args.hidden,
            members=args.members,
            p_nearest=args.p_nearest,
            seed=args.seed,
            calibration_share=args.calibration_share,
            descent=Descent(epochs=args.descent_epochs),
        )
        if fc.kind == "event" and (args.table is not None or len(args.corpus) == 1):
            det = _train_cached(args, cfg)
        else:
            passes = _passes(args.corpus)
            det = train(passes, cfg, progress=bar(len(passes)), workers=args.workers)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    det.meta["environment"] = environment()
    det.save(args.output)
    m = det.meta
    print(
        f"{args.output}: {m['rows']} rows from {m['passes']} passes "
        f"({m['rows_crack']} crack, {m['rows_break']} break) in {time.perf_counter() - t0:.0f} s"
    )
    return 0


def _corpus_table(
    directory: Path,
    cfg: Any,
    variants: list[Any],
    cache: Path | None,
    seed: int,
    workers: int | None,
    name: str,
) -> Any:
    """A corpus's candidate table (railfbg.detect.table.from_corpus, cached in ``cache``), with
    a progress bar over its passes; a bad corpus is a one-line CommandError."""
    from railfbg.detect import table
    from railfbg.errors import CommandError
    from railfbg.progress import bar

    try:
        n = int(json.loads((directory / "manifest.json").read_text())["n_passes"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CommandError(f"{directory}: not a corpus ({exc})") from None
    print(f"{name}: candidate table of {n} passes x {len(variants)} variants")
    try:
        return table.from_corpus(
            directory, cfg.features, variants, cache=cache, seed=seed,
            response_s=cfg.response_s, lead_s=cfg.lead_s, workers=workers, progress=bar(n),
        )  # fmt: skip
    except ValueError as exc:
        raise CommandError(str(exc)) from None


def _train_cached(args: argparse.Namespace, cfg: Any) -> Any:
    """Event training through one corpus's candidate table (cached with --table)."""
    from railfbg.detect.training import train_table
    from railfbg.errors import CommandError

    if len(args.corpus) != 1:
        raise CommandError("--table takes one corpus directory")
    t = _corpus_table(
        args.corpus[0], cfg, cfg.variants(), args.table, cfg.seed, args.workers, "train"
    )
    det = train_table(t, cfg)
    det.meta["corpus"] = str(args.corpus[0])
    det.meta.setdefault("seconds", 0.0)  # not the time taken: the file stays byte-reproducible
    return det


def _evaluate(args: argparse.Namespace) -> int:
    from railfbg.detect import baselines, evaluate, report
    from railfbg.detect.detector import Detector
    from railfbg.detect.rbf import ModelFileError
    from railfbg.detect.thresholds import calibrate
    from railfbg.detect.training import default_features
    from railfbg.errors import CommandError
    from railfbg.progress import bar

    snrs = _floats(args.snr, "--snr")
    test = _passes([args.test])[: args.limit]
    train = _passes([args.train])
    models = args.model or [None]
    detectors: dict[str, Detector] = {}
    for m in models:
        try:
            detectors[m.stem if m else "railfbg (shipped)"] = Detector.load(m)
        except (FileNotFoundError, ModelFileError) as exc:
            raise CommandError(str(exc)) from None
    bands, _ = calibrate(train, default_features(), snr=10.0)
    detectors["fixed acceleration threshold"] = baselines.fixed_threshold(train)
    detectors["thresholds, no network"] = baselines.thresholds_only(bands)
    results = {}
    for name, det in detectors.items():
        print(f"{name}: {len(test)} passes x {len(snrs)} SNRs")
        results[name] = evaluate.run(det, test, snrs, progress=bar(len(test)))
    md = report.write(
        results,
        args.output,
        notes=[
            f"Test corpus `{args.test}` ({len(test)} passes), baselines calibrated on "
            f"`{args.train}` ({len(train)} passes). SNR is the power ratio of the pass's "
            "noise-free acceleration to the added white noise."
        ],
    )
    for goal, reached, met in report.goals(results[next(iter(results))]):
        print(f"  {goal}: {reached} ({'met' if met else 'not met'})")
    print(f"{md}")
    return 0


def _evaluate_heldout(args: argparse.Namespace) -> int:
    from railfbg.detect import heldout, heldout_report, table
    from railfbg.detect.dataset import SensorNoise
    from railfbg.detect.detector import Detector
    from railfbg.detect.rbf import ModelFileError
    from railfbg.detect.rbf_descent import Descent
    from railfbg.detect.training import TrainConfig, train_table
    from railfbg.errors import CommandError, UsageError

    model = None
    if args.model is not None:
        try:
            model = Detector.load(args.model)
        except (FileNotFoundError, ModelFileError) as exc:
            raise CommandError(str(exc)) from None
    try:
        cfg = TrainConfig(
            n_hidden=args.hidden,
            members=args.members,
            p_nearest=args.p_nearest,
            seed=args.seed,
            descent=Descent(epochs=args.descent_epochs),
        )
        if model is not None:  # the folds are trained as the model was
            c = model.meta.get("config", {})
            cfg = TrainConfig(
                features=model.features,
                n_hidden=int(c.get("n_hidden", args.hidden)),
                members=int(c.get("members", args.members)),
                p_nearest=int(c.get("p_nearest", args.p_nearest)),
                seed=int(c.get("seed", args.seed)),
                descent=Descent(**c.get("descent", {"epochs": 0})),
            )
    except (TypeError, ValueError) as exc:
        raise UsageError(f"training configuration: {exc}") from None
    snrs = _floats(args.snr, "--snr")
    rng = np.random.default_rng([cfg.seed, 5])
    variants = [table.Variant(None), *table.white(snrs)]
    variants += [table.Variant(s, SensorNoise.draw(rng)) for s in (30.0, 10.0)]
    tables = args.tables
    tables.mkdir(parents=True, exist_ok=True)

    train = _corpus_table(
        args.train, cfg, cfg.variants(), tables / "train.npz", cfg.seed, args.workers, "train"
    )
    test = _corpus_table(
        args.test, cfg, variants, tables / "test.npz", cfg.seed + 1, args.workers, "test"
    )
    if model is None:
        print("training on every training pass")
        model = train_table(train, cfg)
    inside = heldout.outcomes(model, test)
    folds = heldout.run_folds(train, test, cfg, progress=lambda f: print(f"fold: {f}"))
    notes = [
        f"Training corpus `{args.train}` ({len({r['pass'] for r in train.runs})} passes x "
        f"{len(cfg.variants())} noise variants, randomised physics), test corpus `{args.test}` "
        f"({len({r['pass'] for r in test.runs})} passes, other seeds) at SNR clean, "
        f"{', '.join(f'{s:g}' for s in snrs)} (white noise, an ideal sensor) and 30 and 10 "
        "read by random sensors (gain, coloured noise, spikes). SNR is the power ratio of the "
        "pass's noise-free acceleration to the noise. A detection is an event within 3 m of a "
        "defect; breaks count from 10 mm (the goals'), cracks and squats of every size.",
    ]
    fold_notes = {f.name: f.what for f in heldout.FOLDS if f.name in folds}
    md = heldout_report.write(
        inside,
        folds,
        model.meta,
        args.output,
        notes,
        fold_notes,
        train=train,
        model=model,
        test=test,
    )
    pooled = [o for outs, _, _ in folds.values() for o in outs]
    for goal, reached, met in heldout_report.goal_rows(pooled):
        print(f"  {goal}: {reached} ({'met' if met else 'NOT met'})")
    print(md)
    return 0


def _model_info(args: argparse.Namespace) -> int:
    from railfbg.detect.detector import DEFAULT_MODEL, FORMAT, VERSION
    from railfbg.detect.rbf import ModelFileError, load_npz
    from railfbg.errors import CommandError

    path = args.model or DEFAULT_MODEL
    try:
        _, meta = load_npz(path, FORMAT, (1, VERSION))
    except (FileNotFoundError, ModelFileError) as exc:
        raise CommandError(str(exc)) from None
    print(json.dumps(meta, indent=1))
    return 0
