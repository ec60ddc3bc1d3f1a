"""What the engine hands the display: a bounded ring of estimates and of recent volumes.

The engine's thread only ever appends (a lock held for an append, never a wait); the
display's HTTP threads read copies. Both rings are bounded, so a display nobody reads, or
a browser that stalls, costs the engine nothing but the append.
"""

from __future__ import annotations

import collections
import math
import threading

__all__ = ["EstimateBuffer", "FrameStore", "slim_estimate"]


def _vector(value) -> list[float | None] | None:
    if value is None:
        return None
    return [float(v) if v is not None and math.isfinite(v) else None for v in value]


def _number(value) -> float | None:
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def slim_estimate(estimate: dict) -> dict:
    """The keys the page draws, JSON-ready (non-finite numbers as None).

    ``t`` (s), ``frame``, ``force_N``, ``std_N``, ``raw_force_N``, ``true_force_N`` (or
    None), ``latency_ms``, ``valid``, ``reason``.
    """
    return {
        "t": _number(estimate.get("t")),
        "frame": int(estimate.get("frame", -1)),
        "force_N": _vector(estimate.get("force_N")),
        "std_N": _vector(estimate.get("std_N")),
        "raw_force_N": _vector(estimate.get("raw_force_N")),
        "true_force_N": _vector(estimate.get("true_force_N")),
        "latency_ms": _number(estimate.get("latency_ms")),
        "valid": bool(estimate.get("valid", False)),
        "reason": estimate.get("reason"),
    }


class EstimateBuffer:
    """The last ``maxlen`` estimates, numbered 1, 2, ... as they come.

    Parameters
    ----------
    maxlen : int
        Estimates kept (older ones are forgotten; a reader that fell further behind just
        continues with the oldest kept).
    """

    def __init__(self, maxlen: int = 20000):
        self._items: collections.deque = collections.deque(maxlen=int(maxlen))
        self._cond = threading.Condition()
        self.seq = 0
        self.n_invalid = 0
        self.closed = False

    def append(self, item: dict) -> None:
        """Add one slim estimate (the engine's thread; never blocks for long)."""
        with self._cond:
            self.seq += 1
            if not item["valid"]:
                self.n_invalid += 1
            self._items.append((self.seq, item))
            self._cond.notify_all()

    def close(self) -> None:
        """No more estimates: wake every reader."""
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def wait(self, after: int, timeout: float) -> bool:
        """Wait until an estimate newer than ``after`` exists or the buffer is closed."""
        with self._cond:
            return self._cond.wait_for(lambda: self.seq > after or self.closed, timeout)

    def since(self, after: int, limit: int | None = None) -> tuple[list[dict], int]:
        """Estimates numbered above ``after`` (the newest ``limit``) and the newest number."""
        with self._cond:
            out = []
            for seq, item in reversed(self._items):
                if seq <= after or (limit is not None and len(out) >= limit):
                    break
                out.append(item)
            return out[::-1], self.seq

    def latest(self) -> dict | None:
        with self._cond:
            return self._items[-1][1] if self._items else None

    def window(self, seconds: float) -> tuple[list[dict], int]:
        """Estimates whose ``t`` lies within ``seconds`` of the newest, and its number."""
        with self._cond:
            out = []
            newest = None
            for _, item in reversed(self._items):
                t = item["t"]
                if t is not None:
                    if newest is None:
                        newest = t
                    elif t < newest - seconds:
                        break
                out.append(item)
            return out[::-1], self.seq


class FrameStore:
    """The volumes of the last ``maxlen`` frames, by frame index, with their spacing."""

    def __init__(self, maxlen: int = 16):
        self.maxlen = int(maxlen)
        self._items: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()

    def put(self, index: int, volume, spacing_mm) -> None:
        """Keep a reference to ``volume`` (no copy; the engine does not write into it)."""
        with self._lock:
            self._items[int(index)] = (volume, spacing_mm)
            self._items.move_to_end(int(index))
            while len(self._items) > self.maxlen:
                self._items.popitem(last=False)

    def get(self, index: int | None = None):
        """(index, volume, spacing) of frame ``index`` if kept, else of the newest; or None."""
        with self._lock:
            if not self._items:
                return None
            if index is not None and int(index) in self._items:
                return (int(index), *self._items[int(index)])
            last = next(reversed(self._items))
            return (last, *self._items[last])
