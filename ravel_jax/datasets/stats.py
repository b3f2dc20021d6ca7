"""Feature statistics as LeRobot's meta/stats.json holds them (pi0.5 normalises with q01 / q99).

Every statistic is float64. Vector features `x` [N, D] give per-dimension min, max, mean, std
(population, ddof 0) and the quantiles q01, q10, q50, q90, q99 of `np.quantile` (linear
interpolation), each of shape [D], plus count [1] = [N]. They are exact: computed on all frames.

Camera features are reduced over frames and pixels per channel from a [3, 256] histogram of the
uint8 values, scaled to [0, 1] as LeRobot does, with shape [3, 1, 1]. Because the values are
discrete the histogram gives the same order statistics as sorting every pixel, so the quantiles
equal `np.quantile(frames[..., c] / 255)` and the moments are exact sums; count is [frames].
"""

from __future__ import annotations

import numpy as np

from ravel_jax.datasets.layout import QUANTILES


def vector_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of `x` [N, D] (any real dtype) over axis 0; see the module docstring."""
    x = np.asarray(x, np.float64)
    out = {
        "min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0),
        "count": np.array([x.shape[0]], np.int64),
    }
    for name, q in QUANTILES.items():
        out[name] = np.quantile(x, q, axis=0)
    return out


def pixel_histogram(frames: np.ndarray) -> np.ndarray:
    """[3, 256] int64 counts of each uint8 value per channel of `frames` [T, H, W, 3]."""
    return np.stack([np.bincount(frames[..., c].ravel(), minlength=256) for c in range(3)])


def image_stats(histogram: np.ndarray, frames: int) -> dict[str, np.ndarray]:
    """Stats of the pixels counted in `histogram` [3, 256] over `frames` frames, in [0, 1]."""
    counts = np.asarray(histogram, np.int64)
    values = np.arange(256, dtype=np.float64)
    n = counts.sum(axis=1)
    mean = (counts * values).sum(axis=1) / n
    var = np.maximum((counts * (values - mean[:, None]) ** 2).sum(axis=1) / n, 0.0)
    cumulative = np.cumsum(counts, axis=1)

    def ranked(k: np.ndarray) -> np.ndarray:
        # value of the k-th smallest pixel (0-based) of each channel
        return np.array([np.searchsorted(cumulative[c], k[c], side="right") for c in range(3)],
                        np.float64)

    out = {
        "min": ranked(np.zeros(3, np.int64)) / 255.0,
        "max": ranked(n - 1) / 255.0,
        "mean": mean / 255.0,
        "std": np.sqrt(var) / 255.0,
    }
    for name, q in QUANTILES.items():
        position = q * (n - 1)
        lo = np.floor(position).astype(np.int64)
        hi = np.ceil(position).astype(np.int64)
        low, high = ranked(lo) / 255.0, ranked(hi) / 255.0
        out[name] = low + (position - lo) * (high - low)
    out = {name: value.reshape(3, 1, 1) for name, value in out.items()}
    out["count"] = np.array([frames], np.int64)
    return {name: out[name] for name in ("min", "max", "mean", "std", "count", *QUANTILES)}
