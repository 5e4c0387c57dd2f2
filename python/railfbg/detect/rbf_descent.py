"""End-to-end training of an RBF network's parameters by gradient descent.

The classical design (railfbg.detect.rbf: k-means centres, p-nearest widths, least-squares
output weights) places the Gaussians without looking at the classes' boundary and measures
distance in every standardised input alike, so in 44 inputs most of each distance is inputs
that do not separate the classes. Starting from that fit, :func:`descend` moves every parameter
to lower the class-balanced softmax cross-entropy of the outputs: the centres, the widths (as
log widths), the output weights and bias, and one scale per input (as a log scale, shared by
all centres, so it folds into the network's ``std`` and the file format and prediction are
unchanged). Minibatch Adam (Kingma & Ba 2015) with an L2 penalty on the output weights;
seeded, so it is reproducible.

The outputs become class logits instead of least-squares one-hot estimates; the detector's
calibration (railfbg.detect.calibrate) maps either to probabilities.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

LOGIT_GAIN = 4.0
"""The least-squares weights (outputs near 0 or 1) are multiplied by this to start as logits:
a softmax over outputs 0 and 4 gives the argmax class about 0.96."""


@dataclass(frozen=True)
class Descent:
    """How :func:`descend` runs: ``epochs`` passes over the rows (0: none), minibatches of
    ``batch`` rows, Adam's step ``rate``, the L2 penalty ``l2`` on the output weights."""

    epochs: int = 0
    batch: int = 2048
    rate: float = 0.01
    l2: float = 1e-4

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.batch < 1 or not self.rate > 0 or not self.l2 >= 0:
            raise ValueError(
                "descent needs epochs >= 0, batch >= 1, rate > 0 and l2 >= 0, not "
                f"{self.epochs}, {self.batch}, {self.rate}, {self.l2}"
            )


@dataclass
class Parameters:
    """An RBF network's trainable arrays in standardised input units ``u = (x - mean) / std``:
    the network computes ``phi_k = exp(-|u * exp(log_scale) - c_k|^2 / (2 exp(2 log_width_k)))``
    and ``out = phi @ weights + bias``."""

    centres: FloatArray
    """float64[K, d]"""
    log_width: FloatArray
    """float64[K]"""
    weights: FloatArray
    """float64[K, m]"""
    bias: FloatArray
    """float64[m]"""
    log_scale: FloatArray
    """float64[d]"""

    def arrays(self) -> list[FloatArray]:
        return [self.centres, self.log_width, self.weights, self.bias, self.log_scale]


def loss_and_gradients(
    p: Parameters, u: FloatArray, labels: npt.NDArray[np.int64], row_w: FloatArray, l2: float
) -> tuple[float, list[FloatArray]]:
    """The weighted mean softmax cross-entropy of rows ``u`` (standardised inputs) with class
    ``labels`` and row weights ``row_w``, plus ``l2/2 |weights|^2``, and its gradients with
    respect to :meth:`Parameters.arrays` (in that order)."""
    s = np.exp(p.log_scale)
    z = u * s
    d2 = np.maximum(
        (z * z).sum(1)[:, None] + (p.centres * p.centres).sum(1)[None, :] - 2.0 * z @ p.centres.T,
        0.0,
    )
    w2 = np.exp(2.0 * p.log_width)
    phi = np.exp(-d2 / (2.0 * w2))
    out = phi @ p.weights + p.bias
    out = out - out.max(1, keepdims=True)
    e = np.exp(out)
    prob = e / e.sum(1, keepdims=True)
    total = row_w.sum()
    rows = np.arange(u.shape[0])
    loss = float(-(row_w * np.log(prob[rows, labels])).sum() / total)
    loss += 0.5 * l2 * float((p.weights**2).sum())
    g = prob
    g[rows, labels] -= 1.0
    g *= (row_w / total)[:, None]
    g_weights = phi.T @ g + l2 * p.weights
    g_bias = g.sum(0)
    g_phi = g @ p.weights.T
    g_d2 = g_phi * phi * (-0.5 / w2)
    g_log_width = (g_phi * phi * d2 / w2).sum(0)
    g_z = 2.0 * (g_d2.sum(1)[:, None] * z - g_d2 @ p.centres)
    g_centres = -2.0 * (g_d2.T @ z - g_d2.sum(0)[:, None] * p.centres)
    g_log_scale = (g_z * z).sum(0)
    return loss, [g_centres, g_log_width, g_weights, g_bias, g_log_scale]


def descend(
    p: Parameters,
    u: FloatArray,
    labels: npt.NDArray[np.int64],
    row_w: FloatArray,
    how: Descent,
    seed: int,
) -> Parameters:
    """``p`` after ``how.epochs`` epochs of minibatch Adam on :func:`loss_and_gradients` (the
    arrays of ``p`` are updated in place and returned)."""
    params = p.arrays()
    first = [np.zeros_like(a) for a in params]
    second = [np.zeros_like(a) for a in params]
    b1, b2, eps = 0.9, 0.999, 1e-8
    rng = np.random.default_rng([seed, 77])
    step = 0
    n = u.shape[0]
    for _ in range(how.epochs):
        order = rng.permutation(n)
        for i in range(0, n, how.batch):
            idx = order[i : i + how.batch]
            _, grads = loss_and_gradients(p, u[idx], labels[idx], row_w[idx], how.l2)
            step += 1
            for a, g, m, v in zip(params, grads, first, second, strict=True):
                m *= b1
                m += (1.0 - b1) * g
                v *= b2
                v += (1.0 - b2) * g * g
                a -= how.rate * (m / (1.0 - b1**step)) / (np.sqrt(v / (1.0 - b2**step)) + eps)
    return p
