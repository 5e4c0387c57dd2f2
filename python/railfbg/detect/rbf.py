"""The paper's classifier: a radial-basis-function network with one hidden layer and one output.

Training is the classical three-step design (Moody & Darken): centres by k-means on standardised
inputs, each width by the p-nearest-centre rule, output weights (with a bias) by regularised
linear least squares. Given the centres and widths the output layer is linear, so the fit is a
single solve with no iteration to converge, and it is reproducible from the seed.

Files are .npz with the arrays and a JSON metadata string; ``allow_pickle=False`` always.
"""

from __future__ import annotations

import dataclasses
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import scipy.cluster.vq
import scipy.linalg

from railfbg.detect.rbf_descent import LOGIT_GAIN, Descent, Parameters, descend
from railfbg.errors import RailfbgError

FloatArray = npt.NDArray[np.float64]

FORMAT = "railfbg.rbf"
VERSION = 1
_CHUNK = 8192  # rows per Gram-matrix update in training
_ROWS = 2048  # rows per prediction block (n x K x d temporaries stay a few MB)


class ModelFileError(RailfbgError, ValueError):
    """A model file that is corrupt, of another format or version, or inconsistent."""


@dataclass
class RBFNetwork:
    """``y(x) = sum_i w_i exp(-|z - c_i|^2 / (2 s_i^2)) + b``, with ``z = (x - mean) / std``."""

    centres: FloatArray
    """float64[K, d], in standardised input units."""
    widths: FloatArray
    """float64[K], the Gaussian widths s_i (standardised units)."""
    weights: FloatArray
    """float64[K + 1] (or [K + 1, outputs]): output weights, then the bias."""
    mean: FloatArray
    """float64[d], input means used for standardising."""
    std: FloatArray
    """float64[d], input standard deviations (1 where an input was constant)."""
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_inputs(self) -> int:
        return int(self.centres.shape[1])

    @property
    def n_hidden(self) -> int:
        return int(self.centres.shape[0])

    def _check(self, x: npt.ArrayLike) -> FloatArray:
        a = np.asarray(x, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != self.n_inputs:
            raise ValueError(f"inputs must be (n, {self.n_inputs}), not {a.shape}")
        return a

    def hidden(self, x: npt.ArrayLike) -> FloatArray:
        """Hidden-layer activations plus a column of ones: float64[n, K + 1]."""
        z = (self._check(x) - self.mean) / self.std
        # Elementwise, not a BLAS product: each row's result must not depend on how many rows
        # come with it, so that streaming and batch detection agree to the bit.
        d2 = np.zeros((z.shape[0], self.centres.shape[0]))
        for i in range(z.shape[1]):
            d2 += (z[:, i, None] - self.centres[None, :, i]) ** 2
        phi = np.exp(-d2 / (2.0 * self.widths**2))
        return np.hstack([phi, np.ones((phi.shape[0], 1))])

    @property
    def n_outputs(self) -> int:
        return 1 if self.weights.ndim == 1 else int(self.weights.shape[1])

    def predict(self, x: npt.ArrayLike) -> FloatArray:
        """Network output float64[n] (one output) or float64[n, outputs] for inputs
        float64[n, d]."""
        a = self._check(x)
        w = self.weights.reshape(self.weights.shape[0], -1)
        out = np.empty((a.shape[0], w.shape[1]))
        for i in range(0, a.shape[0], _ROWS):
            h = self.hidden(a[i : i + _ROWS])
            # Elementwise, as in hidden(): a row's output must not depend on its neighbours.
            for j in range(w.shape[1]):
                out[i : i + _ROWS, j] = (h * w[:, j]).sum(1)
        return out[:, 0] if self.weights.ndim == 1 else out

    @classmethod
    def fit(
        cls,
        x: npt.ArrayLike,
        y: npt.ArrayLike,
        *,
        n_hidden: int = 100,
        p_nearest: int = 2,
        ridge: float = 1e-6,
        seed: int = 0,
        centres: npt.ArrayLike | None = None,
        balance: bool = False,
        metric: str = "standard",
        descent: Descent | None = None,
    ) -> RBFNetwork:
        """Train on inputs float64[n, d] and targets float64[n] (one output) or
        float64[n, outputs] (e.g. one column per class, one-hot).

        ``n_hidden`` centres by k-means++ (seeded), unless ``centres`` are given in input units.
        Width of each centre: the rms distance to its ``p_nearest`` nearest other centres.
        Output weights: ``(P^T P + lambda I) w = P^T y`` with ``lambda = ridge * trace(P^T P) /
        (K + 1)`` (the bias is not shrunk).

        ``balance``: the classes (distinct target values) are rare and common alike, so with
        it each class gets an equal share of the centres (k-means within the class) and an
        equal total weight in the least squares; without it a rare class is drowned by the
        common one (the defect rows are a few percent of running).

        ``metric``: "standard" (distances in standardised inputs) or "fisher": each standardised
        input is also weighted by the square root of its Fisher ratio (between-class over
        within-class variance, over the mean ratio; at least FISHER_FLOOR), so that inputs that
        separate the classes dominate the distances and the Gaussians are not spent on inputs
        that do not. The weights fold into ``std``: files and prediction are unchanged.

        ``descent``: then train every parameter end to end from that fit (centres, widths,
        output weights, one scale per input folded into ``std``) on the class-balanced softmax
        cross-entropy (railfbg.detect.rbf_descent); the outputs become class logits. Needs
        one-hot targets (one column per class).
        """
        xa = np.asarray(x, dtype=np.float64)
        ya = np.asarray(y, dtype=np.float64)
        if xa.ndim != 2 or ya.ndim not in (1, 2) or ya.shape[0] != xa.shape[0]:
            raise ValueError(
                f"x must be (n, d) and y (n,) or (n, m), not {xa.shape} and {ya.shape}"
            )
        if not (np.all(np.isfinite(xa)) and np.all(np.isfinite(ya))):
            raise ValueError("training data contain NaN or inf")
        if n_hidden < 1 or p_nearest < 1 or not ridge >= 0:
            raise ValueError("n_hidden and p_nearest must be >= 1 and ridge >= 0")
        tune = descent is not None and descent.epochs > 0
        if tune and (ya.ndim != 2 or ya.shape[1] < 2 or not np.all(ya.sum(1) == 1.0)):
            raise ValueError("descent needs one-hot targets, one column per class")
        mean = xa.mean(0)
        std = xa.std(0)
        std[std == 0] = 1.0
        z = (xa - mean) / std
        # A class is a distinct target (value or row).
        label_of = np.unique(ya.reshape(ya.shape[0], -1), axis=0, return_inverse=True)[1]
        label_of = label_of.reshape(-1)
        if metric not in ("standard", "fisher"):
            raise ValueError(f"metric must be 'standard' or 'fisher', not {metric!r}")
        if metric == "fisher":
            w = fisher_weights(z, label_of)
            z = z * w
            std = std / w
        classes = np.unique(label_of) if balance else np.zeros(1, dtype=np.int64)
        row_w = np.ones(ya.shape[0])
        if centres is None:
            if xa.shape[0] < n_hidden:
                raise ValueError(f"{xa.shape[0]} training samples cannot place {n_hidden} centres")
            if not balance:
                c, _ = scipy.cluster.vq.kmeans2(z, n_hidden, minit="++", seed=seed)
            else:
                share = np.full(classes.size, n_hidden // classes.size)
                share[: n_hidden - share.sum()] += 1
                parts = []
                for label, k_cls in zip(classes, share, strict=True):
                    zc = z[label_of == label]
                    if zc.shape[0] < k_cls:
                        raise ValueError(f"class {label}: {zc.shape[0]} rows for {k_cls} centres")
                    parts.append(scipy.cluster.vq.kmeans2(zc, int(k_cls), minit="++", seed=seed)[0])
                c = np.vstack(parts)
        else:
            c = (np.asarray(centres, dtype=np.float64) - mean) / std
        widths = nearest_widths(c, p_nearest)
        net = cls(
            centres=c,
            widths=widths,
            weights=np.zeros((c.shape[0] + 1, *ya.shape[1:])),
            mean=mean,
            std=std,
        )
        k = c.shape[0] + 1
        gram = np.zeros((k, k))
        rhs = np.zeros((k, *ya.shape[1:]))
        if balance:
            for label in classes:
                on = label_of == label
                row_w[on] = ya.shape[0] / (classes.size * on.sum())
        for i in range(0, xa.shape[0], _CHUNK):
            h = net.hidden(xa[i : i + _CHUNK])
            hw = h * row_w[i : i + _CHUNK, None]
            gram += hw.T @ h
            rhs += hw.T @ ya[i : i + _CHUNK]
        lam = ridge * np.trace(gram) / k
        reg = np.full(k, lam)
        reg[-1] = 0.0
        # lstsq (SVD) rather than a Cholesky solve: with no ridge and centres on the data the
        # normal equations are singular (the bias is redundant), and lstsq takes the minimum-norm
        # solution instead of failing. K is ~100, so the cost is nothing.
        net.weights = scipy.linalg.lstsq(gram + np.diag(reg), rhs)[0]
        if tune:
            assert descent is not None
            net = _descended(net, z, np.argmax(ya, axis=1), row_w, descent, seed)
        net.meta = {
            "n_hidden": int(c.shape[0]),
            "p_nearest": p_nearest,
            "ridge": ridge,
            "seed": seed,
            "balance": balance,
            "n_train": int(xa.shape[0]),
        }
        if tune:
            assert descent is not None
            net.meta["descent"] = dataclasses.asdict(descent)
        return net

    def arrays(self) -> dict[str, FloatArray]:
        """The arrays that define the network (for embedding in a larger model file)."""
        return {
            "centres": self.centres,
            "widths": self.widths,
            "weights": self.weights,
            "mean": self.mean,
            "std": self.std,
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, Any], meta: dict[str, Any], source: str) -> RBFNetwork:
        try:
            net = cls(
                **{
                    k: np.asarray(arrays[k], dtype=np.float64)
                    for k in ("centres", "widths", "weights", "mean", "std")
                },
                meta=meta,
            )
        except KeyError as exc:
            raise ModelFileError(f"{source}: missing array {exc}") from None
        k, d = net.centres.shape if net.centres.ndim == 2 else (-1, -1)
        if (
            k < 1
            or net.widths.shape != (k,)
            or net.weights.ndim not in (1, 2)
            or net.weights.shape[0] != k + 1
            or net.mean.shape != (d,)
            or net.std.shape != (d,)
        ):
            raise ModelFileError(f"{source}: inconsistent array shapes")
        if not all(np.all(np.isfinite(a)) for a in net.arrays().values()):
            raise ModelFileError(f"{source}: non-finite values")
        if np.any(net.widths <= 0) or np.any(net.std <= 0):
            raise ModelFileError(f"{source}: widths and std must be positive")
        return net

    def save(self, path: str | Path) -> None:
        """Write the network as .npz (arrays plus JSON metadata; no pickle)."""
        meta = {"format": FORMAT, "version": VERSION, **self.meta}
        arrays: dict[str, Any] = {"meta_json": np.array(json.dumps(meta)), **self.arrays()}
        np.savez(Path(path), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> RBFNetwork:
        """Read a file written by :meth:`save`; a corrupt or foreign file is a ModelFileError."""
        arrays, meta = load_npz(path, FORMAT, VERSION)
        return cls.from_arrays(arrays, meta, str(path))


def _descended(
    net: RBFNetwork,
    z: FloatArray,
    labels: npt.NDArray[np.int64],
    row_w: FloatArray,
    how: Descent,
    seed: int,
) -> RBFNetwork:
    """``net`` (fitted on standardised rows ``z``) trained end to end by ``how``."""
    w = net.weights.reshape(net.weights.shape[0], -1)
    p = Parameters(
        centres=net.centres.copy(),
        log_width=np.log(net.widths),
        weights=LOGIT_GAIN * w[:-1].copy(),
        bias=LOGIT_GAIN * w[-1].copy(),
        log_scale=np.zeros(z.shape[1]),
    )
    p = descend(p, z, labels, row_w, how, seed)
    return RBFNetwork(
        centres=p.centres,
        widths=np.exp(p.log_width),
        weights=np.vstack([p.weights, p.bias[None, :]]),
        mean=net.mean,
        std=net.std / np.exp(p.log_scale),
    )


def nearest_widths(centres: FloatArray, p: int) -> FloatArray:
    """Width of each centre: rms distance to its ``p`` nearest other centres (a lone centre
    gets 1, the scale of a standardised input)."""
    k = centres.shape[0]
    if k == 1:
        return np.ones(1)
    d2 = ((centres[:, None, :] - centres[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    near = np.sort(d2, axis=1)[:, : min(p, k - 1)]
    w = np.sqrt(near.mean(1))
    # Coincident centres (k-means can leave duplicates) would give zero width.
    positive = w[w > 0]
    floor = 1e-3 * (float(positive.min()) if positive.size else 1.0)
    widths: FloatArray = np.maximum(w, floor)
    return widths


@dataclass
class Committee:
    """Several RBF networks that vote: the mean of their outputs. Each member is fitted on a
    bootstrap resample of the training rows (bagging), which steadies the decision surface of
    Gaussians placed by k-means far better than one larger network does."""

    members: list[RBFNetwork]

    @property
    def n_inputs(self) -> int:
        return self.members[0].n_inputs

    @property
    def meta(self) -> dict[str, Any]:
        return {"committee": len(self.members), "members": [m.meta for m in self.members]}

    def predict(self, x: npt.ArrayLike) -> FloatArray:
        out: FloatArray = np.mean([m.predict(x) for m in self.members], axis=0)
        return out

    def arrays(self) -> dict[str, FloatArray]:
        return {
            f"m{k}/{name}": a for k, m in enumerate(self.members) for name, a in m.arrays().items()
        }

    @classmethod
    def fit(
        cls,
        x: npt.ArrayLike,
        y: npt.ArrayLike,
        *,
        members: int,
        seed: int = 0,
        rows: int | None = None,
        **kw: Any,
    ) -> Committee:
        """``members`` networks (``RBFNetwork.fit`` with ``kw``), each on a bootstrap
        resample of ``rows`` rows (default: as many as given) drawn from ``seed``."""
        xa = np.asarray(x, dtype=np.float64)
        ya = np.asarray(y, dtype=np.float64)
        rng = np.random.default_rng([seed, 13])
        n = xa.shape[0] if rows is None else min(rows, xa.shape[0])
        nets = []
        for k in range(members):
            idx = np.sort(rng.choice(xa.shape[0], n, replace=True))
            nets.append(RBFNetwork.fit(xa[idx], ya[idx], seed=seed + k, **kw))
        return cls(nets)

    @classmethod
    def from_arrays(cls, arrays: dict[str, Any], meta: dict[str, Any], source: str) -> Committee:
        n = meta.get("committee")
        metas = meta.get("members")
        if not isinstance(n, int) or n < 1 or not isinstance(metas, list) or len(metas) != n:
            raise ModelFileError(f"{source}: bad committee metadata")
        members = []
        for k in range(n):
            sub = {a[len(f"m{k}/") :]: v for a, v in arrays.items() if a.startswith(f"m{k}/")}
            members.append(RBFNetwork.from_arrays(sub, metas[k], f"{source} (member {k})"))
        if len({m.n_inputs for m in members}) != 1:
            raise ModelFileError(f"{source}: committee members take different inputs")
        return cls(members)


def network_from_arrays(
    arrays: dict[str, Any], meta: dict[str, Any], source: str
) -> RBFNetwork | Committee:
    """An RBF network or a committee of them, as its metadata says."""
    if "committee" in meta:
        return Committee.from_arrays(arrays, meta, source)
    return RBFNetwork.from_arrays(arrays, meta, source)


FISHER_FLOOR = 0.05
"""The least weight an input keeps under the Fisher metric (none is dropped outright)."""


def fisher_weights(z: FloatArray, labels: npt.ArrayLike) -> FloatArray:
    """Per-input weights sqrt(F_d / mean F), F_d = the variance of the class means over the
    mean within-class variance of standardised inputs ``z`` (classes weighted alike), floored
    at :data:`FISHER_FLOOR`."""
    lab = np.asarray(labels)
    classes = np.unique(lab)
    if classes.size < 2:
        return np.ones(z.shape[1])
    means = np.array([z[lab == c].mean(axis=0) for c in classes])
    within = np.mean([z[lab == c].var(axis=0) for c in classes], axis=0)
    f = means.var(axis=0) / (within + 1e-12)
    if not np.any(f > 0):
        return np.ones(z.shape[1])
    out: FloatArray = np.maximum(np.sqrt(f / f.mean()), FISHER_FLOOR)
    return out


def load_npz(
    path: str | Path, fmt: str, version: int | tuple[int, ...]
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Arrays and metadata of a railfbg .npz model file (of one of the ``version`` s), with
    clear errors."""
    known = (version,) if isinstance(version, int) else version
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ModelFileError(f"{p}: not a readable .npz model file ({exc})") from None
    try:
        meta = json.loads(str(arrays.pop("meta_json")))
    except (KeyError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{p}: missing or corrupt metadata ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        raise ModelFileError(
            f"{p}: format {meta.get('format') if isinstance(meta, dict) else meta!r}"
            f", expected {fmt!r}"
        )
    if meta.get("version") not in known:
        raise ModelFileError(
            f"{p}: version {meta.get('version')!r} is not supported (this reader knows "
            f"{', '.join(map(str, known))})"
        )
    return arrays, meta
