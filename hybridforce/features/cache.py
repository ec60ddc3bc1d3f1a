"""On-disk cache of per-pair feature vectors, keyed by pair and transformer configuration.

Layout: ``root/<config hash>/<sha1 of the pair key>.npz``, each file holding ``value`` and
the full ``key`` (checked on read). Writes go to a temporary file in the same folder and
are renamed into place, so an interrupted run never leaves a half-written entry and
concurrent workers may share a cache.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hybridforce.atomic import atomic_savez
from hybridforce.progress import progress
from hybridforce.serialization import config_hash, json_safe

__all__ = ["FeatureCache", "feature_config_hash", "pair_keys", "pair_feature_matrix"]

logger = logging.getLogger(__name__)

#: Bumped whenever a change to the feature code changes its values.
FEATURES_VERSION = 3

_NOT_CONFIG = {"cache_dir", "device"}


def feature_config_hash(transformer, **extra) -> str:
    """16 hex digits identifying a transformer's class, parameters and ``extra`` values.

    Parameters that do not change the values (``cache_dir``, ``device``) are left out.
    """
    params = {k: v for k, v in transformer.get_params(deep=False).items()
              if k not in _NOT_CONFIG}
    payload = {"class": type(transformer).__name__, "version": FEATURES_VERSION,
               "params": json_safe(params), **json_safe(extra)}
    return config_hash(payload, length=16)


def pair_keys(X) -> list[str]:
    """Cache keys of the pairs in ``X``: ``X.keys()`` for a PairArray, else content hashes."""
    keys = getattr(X, "keys", None)
    if callable(keys):
        return list(keys())
    return ["sha1:" + hashlib.sha1(np.ascontiguousarray(X[i], dtype=np.float32).tobytes())
            .hexdigest() for i in range(len(X))]


class FeatureCache:
    """A folder of cached feature vectors.

    Parameters
    ----------
    root : str or Path
        Cache folder (created on first write).

    Examples
    --------
    >>> cache = FeatureCache("reports/cache")                    # doctest: +SKIP
    >>> v = cache.get_or_compute("abc123/ds:0", lambda: np.ones(3))  # doctest: +SKIP
    """

    def __init__(self, root):
        self.root = Path(root)

    def path(self, key: str) -> Path:
        """File of ``key``; a ``"<config>/<pair key>"`` key gets its own config folder."""
        folder, _, name = key.rpartition("/")
        digest = hashlib.sha1(name.encode()).hexdigest()
        return self.root / folder / f"{digest}.npz" if folder else self.root / f"{digest}.npz"

    def get(self, key: str) -> np.ndarray | None:
        """The cached value of ``key``, or None (also for unreadable or foreign entries)."""
        path = self.path(key)
        if not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                if str(data["key"]) != key:
                    logger.warning("cache entry %s holds another key; ignoring it", path)
                    return None
                return np.array(data["value"])
        except (OSError, ValueError, KeyError) as exc:
            logger.warning("unreadable cache entry %s (%s); recomputing", path, exc)
            return None

    def put(self, key: str, value) -> None:
        """Store ``value`` under ``key`` atomically."""
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_savez(path, key=np.asarray(key), value=np.asarray(value))

    def get_or_compute(self, key: str, fn: Callable[[], np.ndarray]) -> np.ndarray:
        """Return the cached value of ``key``, computing and storing ``fn()`` if missing."""
        value = self.get(key)
        if value is None:
            value = np.asarray(fn())
            self.put(key, value)
        return value

    def __contains__(self, key: str) -> bool:
        return self.get(key) is not None

    def __repr__(self) -> str:
        return f"FeatureCache({str(self.root)!r})"


def pair_feature_matrix(transformer, X, n_features: int, spacing_mm,
                        compute: Callable[[int], np.ndarray]) -> np.ndarray:
    """The ``(n_pairs, n_features)`` float64 features of pairs ``X``, one pair at a time.

    ``compute(i)`` gives the features of pair ``i``; with ``transformer.cache_dir`` set,
    each pair's vector is read from (or written to) a :class:`FeatureCache` under the
    transformer's configuration hash (its parameters and the resolved ``spacing_mm``) and
    the pair's content key, so an unchanged pair is never computed twice.
    """
    n = len(X)
    out = np.empty((n, n_features), dtype=np.float64)
    cache = FeatureCache(transformer.cache_dir) if transformer.cache_dir else None
    if cache is not None:
        config = feature_config_hash(transformer, spacing_mm_resolved=list(spacing_mm))
        keys = pair_keys(X)
    for i in progress(range(n), total=n, desc=type(transformer).__name__):
        out[i] = (cache.get_or_compute(f"{config}/{keys[i]}", lambda i=i: compute(i))
                  if cache is not None else compute(i))
    return out
