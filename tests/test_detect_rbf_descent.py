"""End-to-end training of RBF networks (railfbg.detect.rbf_descent): the gradients against
finite differences, what descent learns on problems whose answer is known, files, errors."""

from __future__ import annotations

import numpy as np
import pytest

from railfbg.detect import RBFNetwork
from railfbg.detect.rbf_descent import Descent, Parameters, loss_and_gradients


def _params(rng: np.random.Generator, k: int, d: int, m: int) -> Parameters:
    return Parameters(
        centres=rng.normal(size=(k, d)),
        log_width=rng.normal(0.0, 0.3, k),
        weights=rng.normal(size=(k, m)),
        bias=rng.normal(size=m),
        log_scale=rng.normal(0.0, 0.3, d),
    )


def test_gradients_match_central_differences() -> None:
    rng = np.random.default_rng(0)
    p = _params(rng, 5, 3, 3)
    u = rng.normal(size=(40, 3))
    labels = rng.integers(0, 3, 40)
    row_w = rng.uniform(0.5, 2.0, 40)
    _, grads = loss_and_gradients(p, u, labels, row_w, l2=0.01)
    h = 1e-6
    for a, g in zip(p.arrays(), grads, strict=True):
        num = np.zeros_like(a)
        for i in np.ndindex(a.shape):
            keep = a[i]
            a[i] = keep + h
            up, _ = loss_and_gradients(p, u, labels, row_w, 0.01)
            a[i] = keep - h
            down, _ = loss_and_gradients(p, u, labels, row_w, 0.01)
            a[i] = keep
            num[i] = (up - down) / (2 * h)
        np.testing.assert_allclose(g, num, rtol=1e-5, atol=1e-8)


def _two_classes(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Input 0 carries the class (the sign of a shifted normal); inputs 1-4 are noise."""
    labels = rng.integers(0, 2, n)
    x = rng.normal(size=(n, 5))
    x[:, 0] = np.where(labels == 1, 1.0, -1.0) + 0.4 * rng.normal(size=n)
    return x, np.eye(2)[labels]


def test_descent_learns_which_input_matters() -> None:
    # Four of the five inputs are noise: the classical fit spends its distances on them alike;
    # descent shrinks their scales against the informative input's and classifies better.
    rng = np.random.default_rng(1)
    x, y = _two_classes(rng, 3000)
    xt, yt = _two_classes(rng, 3000)
    plain = RBFNetwork.fit(x, y, n_hidden=20, p_nearest=4, seed=0, balance=True)
    tuned = RBFNetwork.fit(
        x, y, n_hidden=20, p_nearest=4, seed=0, balance=True, descent=Descent(epochs=40)
    )
    gain = plain.std / tuned.std  # each input's learned scale
    assert gain[0] > 1.5 * gain[1:].max()

    def errors(net: RBFNetwork) -> float:
        return float(np.mean(np.argmax(net.predict(xt), 1) != np.argmax(yt, 1)))

    # The Bayes error is Phi(-1 / 0.4) = 0.6 %.
    assert errors(tuned) < 0.01
    assert errors(tuned) < errors(plain)
    assert tuned.meta["descent"]["epochs"] == 40


def test_descent_is_reproducible_and_round_trips(tmp_path) -> None:
    rng = np.random.default_rng(2)
    x, y = _two_classes(rng, 800)
    kw = dict(n_hidden=10, p_nearest=3, seed=5, balance=True, descent=Descent(epochs=5))
    a = RBFNetwork.fit(x, y, **kw)
    b = RBFNetwork.fit(x, y, **kw)
    np.testing.assert_array_equal(a.predict(x), b.predict(x))
    a.save(tmp_path / "net.npz")
    np.testing.assert_array_equal(RBFNetwork.load(tmp_path / "net.npz").predict(x), a.predict(x))


def test_descent_errors() -> None:
    rng = np.random.default_rng(3)
    x, y = _two_classes(rng, 200)
    with pytest.raises(ValueError, match="one-hot"):
        RBFNetwork.fit(x, y[:, 1] * 0.7, n_hidden=4, descent=Descent(epochs=1))
    for bad in (dict(epochs=-1), dict(batch=0), dict(rate=0.0), dict(l2=-1.0)):
        with pytest.raises(ValueError, match="descent needs"):
            Descent(**bad)  # type: ignore[arg-type]
    # No epochs: the classical fit, bit for bit.
    np.testing.assert_array_equal(
        RBFNetwork.fit(x, y, n_hidden=4, descent=Descent()).predict(x),
        RBFNetwork.fit(x, y, n_hidden=4).predict(x),
    )
