"""A small tanh network held as plain arrays: fitted by scikit-learn, evaluated by numpy.

The thesis' actuator models (seed 000, sec. 2.1.2: two-layer feed-forward networks, tansig
hidden units and a linear output, trained by Levenberg-Marquardt) are fitted here with
scikit-learn's :class:`~sklearn.neural_network.MLPRegressor` (``solver="lbfgs"``, the
quasi-Newton method closest to Levenberg-Marquardt for a net this small) on standardised
inputs and target. What a calibration keeps is the network's weights (``coefs_``,
``intercepts_``) and the scalers' means and scales as numpy arrays, so a parameter file
holds numbers, never a pickled object, and :func:`predict` rebuilds the output from them.

>>> x = np.linspace(-1.0, 1.0, 200)[:, None]
>>> net = fit_mlp(x, 3.0 * np.tanh(2.0 * x[:, 0]) + 1.0, hidden=2, seed=0)
>>> round(float(predict(net, np.array([[0.5]]))[0]), 1)       # 3 tanh(1) + 1 = 3.28
3.3
>>> sorted(to_params(net, "f_"))[:3]
['f_b0', 'f_b1', 'f_w0']
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

_FIELDS = ("w0", "b0", "w1", "b1", "x_mean", "x_scale", "y_mean", "y_scale")


@dataclass(frozen=True)
class TanhNet:
    """``y = y_mean + y_scale * (b1 + w1 . tanh(b0 + w0 . (x - x_mean) / x_scale))``.

    Parameters
    ----------
    w0, b0 : ndarray
        Hidden layer: weights (inputs x units) and biases (units).
    w1, b1 : ndarray
        Linear output: weights (units x 1) and bias (1).
    x_mean, x_scale, y_mean, y_scale : ndarray
        The standardisation of the inputs (one per input) and of the target (one each).
    """

    w0: np.ndarray
    b0: np.ndarray
    w1: np.ndarray
    b1: np.ndarray
    x_mean: np.ndarray
    x_scale: np.ndarray
    y_mean: np.ndarray
    y_scale: np.ndarray

    def __post_init__(self):
        k, h = np.shape(self.w0) if np.ndim(self.w0) == 2 else (0, 0)
        shapes = {"w0": (k, h), "b0": (h,), "w1": (h, 1), "b1": (1,), "x_mean": (k,), "x_scale": (k,),
                  "y_mean": (1,), "y_scale": (1,)}
        for name, shape in shapes.items():
            a = getattr(self, name)
            if np.shape(a) != shape or k == 0 or h == 0:
                raise ValueError(f"{name}: a tanh network's {name} has shape {shape} (inputs {k}, units {h}),"
                                 f" got {np.shape(a)}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name}: holds a value that is not finite")
        for name in ("x_scale", "y_scale"):
            if np.any(np.asarray(getattr(self, name)) <= 0):
                raise ValueError(f"{name}: a scale must be positive")

    @property
    def n_inputs(self) -> int:
        return int(np.shape(self.w0)[0])

    @property
    def n_units(self) -> int:
        return int(np.shape(self.w0)[1])


def fit_mlp(x: np.ndarray, y: np.ndarray, hidden: int = 3, alpha: float = 1e-4, seed: int = 0,
            max_iter: int = 500) -> TanhNet:
    """One hidden layer of ``hidden`` tanh units fitted to ``y`` (n) from ``x`` (n x k)."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.neural_network import MLPRegressor

    x = np.asarray(x, float)
    y = np.asarray(y, float).ravel()
    if x.ndim != 2 or x.shape[0] != y.size or y.size < 10 * (hidden + 1) * (x.shape[1] + 1):
        raise ValueError(f"a network of {hidden} units needs more samples than {y.size} (inputs {x.shape})")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("the training data hold a value that is not finite")
    x_mean, x_scale = x.mean(axis=0), x.std(axis=0)
    y_mean, y_scale = np.array([y.mean()]), np.array([y.std()])
    if np.any(x_scale <= 0) or y_scale[0] <= 0:
        raise ValueError("an input or the target is constant: nothing to fit")
    net = MLPRegressor(hidden_layer_sizes=(hidden,), activation="tanh", solver="lbfgs", alpha=alpha,
                       max_iter=max_iter, tol=1e-9, random_state=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        net.fit((x - x_mean) / x_scale, (y - y_mean[0]) / y_scale[0])
    return TanhNet(net.coefs_[0], net.intercepts_[0], net.coefs_[1], net.intercepts_[1],
                   x_mean, x_scale, y_mean, y_scale)


def predict(net: TanhNet, x: np.ndarray) -> np.ndarray:
    """The network's output for ``x`` (n x k), numpy only."""
    z = np.tanh(((np.asarray(x, float) - net.x_mean) / net.x_scale) @ net.w0 + net.b0)
    return net.y_mean[0] + net.y_scale[0] * (z @ net.w1[:, 0] + net.b1[0])


def zero_net(n_inputs: int) -> TanhNet:
    """A network of one unit whose output is 0 whatever its input (a placeholder)."""
    z = lambda *shape: np.zeros(shape)  # noqa: E731
    return TanhNet(z(n_inputs, 1), z(1), z(1, 1), z(1), z(n_inputs), np.ones(n_inputs), z(1), np.ones(1))


def to_params(net: TanhNet, prefix: str) -> dict[str, np.ndarray]:
    """The network as named float arrays (``<prefix>w0`` ...) for a parameter file."""
    return {prefix + name: np.asarray(getattr(net, name), np.float64) for name in _FIELDS}


def from_params(params: Mapping[str, Any], prefix: str) -> TanhNet:
    """The network back from :func:`to_params`' arrays; ValueError naming what is wrong."""
    missing = [prefix + n for n in _FIELDS if prefix + n not in params]
    if missing:
        raise ValueError(f"{missing[0]}: a network parameter is missing")
    arrays = {}
    for name in _FIELDS:
        a = np.asarray(params[prefix + name])
        if a.dtype.kind not in "iuf":
            raise ValueError(f"{prefix + name}: must be an array of numbers, got dtype {a.dtype}")
        arrays[name] = a.astype(np.float64)
    try:
        return TanhNet(**arrays)
    except ValueError as err:        # named as the parameter file names it
        raise ValueError(prefix + str(err)) from None
