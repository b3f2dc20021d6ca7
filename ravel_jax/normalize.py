"""Normalisation statistics (openpi's norm_stats.json) and the normalisations that use them.

openpi stores one `NormStats` per data key (`state`, `actions`) in
`<checkpoint>/assets/<asset_id>/norm_stats.json`, laid out as
`{"norm_stats": {"state": {"mean": [...], "std": [...], "q01": [...], "q99": [...]}, ...}}`.
The statistics have the robot's native dimension D (before padding to the model's action_dim);
q01 and q99 may be absent (null) for z-score-only stats.

The normalisations are openpi's, to the same float arithmetic:

* quantile (pi0.5, pi0-FAST): `(x - q01) / (q99 - q01 + 1e-6) * 2 - 1`, unclipped, using the first
  dim(x) entries of the stats; the inverse applies to the first D dims only and passes the rest
  (the padding) through;
* z-score (pi0): `(x - mean) / (std + 1e-6)`, using the first dim(x) entries; the inverse
  `x * (std + 1e-6) + mean` with the stats padded by mean 0 and std 1, so padded dims are
  scaled by (1 + 1e-6), as openpi does.

Arrays: numpy inputs are computed in float64 against the float64 statistics (openpi's stats are
float64 numpy arrays) and come back as float64; callers cast at the model boundary. jax inputs
(including tracers, so the functions can be jitted) are computed in the input's dtype.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import json
import os
import pathlib
import tempfile
from collections.abc import Iterable, Iterator, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ravel_jax.errors import NormStatsError

NORM_STATS_FILENAME = "norm_stats.json"
_EPS = 1e-6


@dataclasses.dataclass(frozen=True, eq=False)
class NormStats:
    """Statistics of one data key, each a float64 vector of the key's native dimension D.

    `source` says where the stats came from (`<file>: <key>`) and is used in error messages.
    """

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray | None = None
    q99: np.ndarray | None = None
    source: str = "<in memory>"

    def __post_init__(self):
        if (self.q01 is None) != (self.q99 is None):
            missing = "q01" if self.q01 is None else "q99"
            raise NormStatsError(f"{self.source}: has one quantile but not {missing!r}")
        dims = {}
        for name in ("mean", "std", "q01", "q99"):
            value = getattr(self, name)
            if value is None:
                continue
            value = np.asarray(value, dtype=np.float64)
            if value.ndim != 1:
                raise NormStatsError(
                    f"{self.source}: {name!r} must be a vector, found shape {value.shape}"
                )
            object.__setattr__(self, name, value)
            dims[name] = value.shape[0]
        if len(set(dims.values())) != 1:
            raise NormStatsError(f"{self.source}: the statistics disagree in length: {dims}")

    @property
    def dim(self) -> int:
        return self.mean.shape[0]

    @property
    def has_quantiles(self) -> bool:
        return self.q01 is not None

    def equals(self, other: NormStats) -> bool:
        """Exact equality of every statistic (the `source` label is ignored)."""
        for name in ("mean", "std", "q01", "q99"):
            a, b = getattr(self, name), getattr(other, name)
            if (a is None) != (b is None) or (a is not None and not np.array_equal(a, b)):
                return False
        return True


class NormStatsSet(collections.abc.Mapping):
    """Read-only mapping data key -> `NormStats`, as loaded from one norm_stats.json.

    Looking up a key that is not there raises `NormStatsError` naming the file and the key.
    """

    def __init__(self, stats: Mapping[str, NormStats], source: str = "<in memory>"):
        self._stats = dict(stats)
        self.source = source

    def __getitem__(self, key: str) -> NormStats:
        try:
            return self._stats[key]
        except KeyError:
            raise NormStatsError(
                f"{self.source}: no norm stats for {key!r} (it has {sorted(self._stats)})"
            ) from None

    def __contains__(self, key: object) -> bool:
        return key in self._stats

    def __iter__(self) -> Iterator[str]:
        return iter(self._stats)

    def __len__(self) -> int:
        return len(self._stats)

    def __repr__(self) -> str:
        dims = {key: stats.dim for key, stats in self._stats.items()}
        return f"NormStatsSet({self.source!r}, dims={dims})"


def _stats_file(path_or_dir: str | os.PathLike) -> pathlib.Path:
    path = pathlib.Path(path_or_dir)
    return path if path.suffix == ".json" else path / NORM_STATS_FILENAME


def load_norm_stats(path_or_dir: str | os.PathLike) -> NormStatsSet:
    """Reads openpi's norm_stats.json: a file path, or the asset folder that holds it."""
    path = _stats_file(path_or_dir)
    try:
        text = path.read_text()
    except OSError as err:
        raise NormStatsError(f"{path}: cannot read norm stats ({err.strerror})") from err
    try:
        document = json.loads(text)
    except json.JSONDecodeError as err:
        raise NormStatsError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(document, dict) or not isinstance(document.get("norm_stats"), dict):
        raise NormStatsError(f"{path}: no top-level 'norm_stats' object")
    stats = {}
    for key, entry in document["norm_stats"].items():
        source = f"{path}: {key}"
        if not isinstance(entry, dict):
            raise NormStatsError(f"{source}: expected an object with mean/std/q01/q99")
        fields = {}
        for name in ("mean", "std", "q01", "q99"):
            value = entry.get(name)
            if value is None:
                if name in ("mean", "std"):
                    raise NormStatsError(f"{source}: missing {name!r}")
                continue
            try:
                fields[name] = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError) as err:
                raise NormStatsError(f"{source}: {name!r} is not a list of numbers") from err
        stats[key] = NormStats(**fields, source=source)
    return NormStatsSet(stats, source=str(path))


def save_norm_stats(path_or_dir: str | os.PathLike, stats: Mapping[str, NormStats]) -> pathlib.Path:
    """Writes norm_stats.json in openpi's layout (indent 2, absent quantiles as null).

    `path_or_dir` is the file or the asset folder (created if needed). The file is written to a
    temporary name and renamed, so a failed write leaves no partial file. Returns the file path.
    Floats are written with Python's round-trip repr, so `load_norm_stats` gives them back exactly.
    """
    path = _stats_file(path_or_dir)
    document = {
        "norm_stats": {
            key: {
                name: None if getattr(entry, name) is None else getattr(entry, name).tolist()
                for name in ("mean", "std", "q01", "q99")
            }
            for key, entry in stats.items()
        }
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=path.parent, suffix=".tmp", delete=False) as tmp:
        json.dump(document, tmp, indent=2)
    os.replace(tmp.name, path)
    return path


def compute_norm_stats(arrays: Iterable[np.ndarray]) -> NormStats:
    """Statistics of the vectors in `arrays`, each of shape [..., D] (action chunks [B, H, D] too).

    All vectors are gathered in memory. mean and std (population, ddof 0) are numpy's; q01 and q99
    are exact quantiles (`np.quantile`, linear interpolation), not openpi's 5000-bin histogram
    approximation, so they differ slightly from openpi's on the same data.
    """
    rows = []
    for index, array in enumerate(arrays):
        array = np.asarray(array, dtype=np.float64)
        if array.ndim == 0 or (rows and array.shape[-1] != rows[0].shape[-1]):
            expected = rows[0].shape[-1] if rows else "at least 1 axis"
            raise NormStatsError(
                f"compute_norm_stats: array {index} has shape {array.shape}; "
                f"expected [..., {expected}]"
            )
        rows.append(array.reshape(-1, array.shape[-1]))
    if not rows or sum(len(r) for r in rows) == 0:
        raise NormStatsError("compute_norm_stats: no data")
    data = np.concatenate(rows)
    return NormStats(
        mean=data.mean(axis=0),
        std=data.std(axis=0),
        q01=np.quantile(data, 0.01, axis=0),
        q99=np.quantile(data, 0.99, axis=0),
        source="compute_norm_stats",
    )


def _backend(x):
    """numpy for host arrays (float64 with the stats), jax.numpy in x's dtype for jax arrays."""
    if isinstance(x, jax.Array):
        return jnp, lambda stat: jnp.asarray(stat, dtype=x.dtype)
    return np, lambda stat: stat


def _check_width(x, stats: NormStats, what: str) -> None:
    if x.shape[-1] > stats.dim:
        raise NormStatsError(
            f"{stats.source}: stats have {stats.dim} dims but the data to {what} has "
            f"{x.shape[-1]} (shape {tuple(x.shape)})"
        )


def _require_quantiles(stats: NormStats) -> None:
    if not stats.has_quantiles:
        raise NormStatsError(
            f"{stats.source}: missing 'q01'/'q99', needed for quantile normalization"
        )


def normalize(x, stats: NormStats, *, use_quantiles: bool):
    """Normalises x [..., d] (d <= D) with the first d entries of the stats."""
    _check_width(x, stats, "normalize")
    _, cast = _backend(x)
    d = x.shape[-1]
    if use_quantiles:
        _require_quantiles(stats)
        q01, q99 = cast(stats.q01[:d]), cast(stats.q99[:d])
        return (x - q01) / (q99 - q01 + _EPS) * 2.0 - 1.0
    return (x - cast(stats.mean[:d])) / (cast(stats.std[:d]) + _EPS)


def unnormalize(x, stats: NormStats, *, use_quantiles: bool):
    """Inverse of `normalize` for x [..., n] with n >= D (the model's padded output).

    Quantile: only the first D dims are mapped back; dims D..n pass through unchanged. Z-score:
    the stats are padded to n with mean 0 and std 1, as openpi does.
    """
    if x.shape[-1] < stats.dim:
        raise NormStatsError(
            f"{stats.source}: stats have {stats.dim} dims but the data to unnormalize has only "
            f"{x.shape[-1]} (shape {tuple(x.shape)})"
        )
    xp, cast = _backend(x)
    d = stats.dim
    if use_quantiles:
        _require_quantiles(stats)
        q01, q99 = cast(stats.q01), cast(stats.q99)
        head = (x[..., :d] + 1.0) / 2.0 * (q99 - q01 + _EPS) + q01
        return xp.concatenate([head, x[..., d:]], axis=-1)
    extra = x.shape[-1] - d
    mean = cast(np.concatenate([stats.mean, np.zeros(extra)]))
    std = cast(np.concatenate([stats.std, np.ones(extra)]))
    return x * (std + _EPS) + mean


def pad_to_dim(x, dim: int, value: float = 0.0):
    """Pads the last axis of x [..., d] with `value` up to `dim` (d <= dim)."""
    if x.shape[-1] > dim:
        raise ValueError(
            f"cannot pad shape {tuple(x.shape)} to {dim} on the last axis: it is wider"
        )
    xp, _ = _backend(x)
    widths = [(0, 0)] * (x.ndim - 1) + [(0, dim - x.shape[-1])]
    return xp.pad(x, widths, constant_values=value)
