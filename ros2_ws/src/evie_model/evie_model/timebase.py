"""Which input belongs to which sample: the project's one alignment rule (docs/conventions.md).

A sample at t_k reports every input over the step that ends at it, ``[t_(k-1), t_k)``. Inputs
arrive in two kinds of stamped streams:

``"command"``
    A pump command stamped t_j answers sample j and acts over ``[t_j, t_(j+1))``: it is the
    input of the first sample stamped strictly after it.
``"sample"``
    A value that already follows the convention (``/evie/truth``'s ``external_force``, a
    force sensor's reading): it is the input of the sample with the same stamp, and of any
    later sample until the next value.

:func:`inputs_into_samples` applies the rule to whole arrays (identification, benchmarks,
evaluation); :class:`InputHold` applies the same rule to a stream (the observer). Nothing
else in the project shifts inputs.
"""

from __future__ import annotations

import bisect
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["InputKind", "INPUT_KINDS", "inputs_into_samples", "InputHold", "TimeLine"]

InputKind = Literal["command", "sample"]
#: The stream kinds (see the module docstring).
INPUT_KINDS: tuple[str, ...] = ("command", "sample")


def _check_kind(kind: str) -> bool:
    """True for a command stream (a value is in effect only strictly after its stamp)."""
    if kind not in INPUT_KINDS:
        raise ValueError(f"input kind must be one of {', '.join(INPUT_KINDS)}, got {kind!r}")
    return kind == "command"


def inputs_into_samples(
    sample_ns: ArrayLike,
    stamps_ns: ArrayLike,
    values: ArrayLike,
    kind: InputKind,
    initial: float = np.nan,
) -> NDArray[np.float64]:
    """The input of each sample from a stamped stream [input units].

    Parameters
    ----------
    sample_ns : array_like of int, shape (N,)
        Sample stamps [ns].
    stamps_ns : array_like of int, shape (M,)
        Stream stamps [ns], in any order (a stable sort keeps equal stamps in arrival
        order; the last of them wins).
    values : array_like, shape (M,)
        Stream values.
    kind : {"command", "sample"}
        How the stream is stamped (module docstring).
    initial : float
        The input of samples before the stream's first value (default NaN: unknown).

    Returns
    -------
    ndarray, shape (N,)
    """
    strict = _check_kind(kind)
    t = np.asarray(sample_ns, dtype=np.int64)
    s = np.asarray(stamps_ns, dtype=np.int64)
    v = np.asarray(values, dtype=float)
    order = np.argsort(s, kind="stable")
    s, v = s[order], v[order]
    idx = np.searchsorted(s, t, side="left" if strict else "right") - 1
    out = np.where(idx >= 0, v[np.maximum(idx, 0)] if v.size else initial, initial)
    return np.asarray(out, dtype=float)


class InputHold:
    """The input of a sample from a stream, as it arrives (:func:`inputs_into_samples` live).

    ``value_at(t)`` is the value of the latest sample stamped before ``t`` (a command) or at
    or before ``t`` (a sample-stamped value), ``initial`` before the first. Values must come
    in stamp order; history older than ``keep_ns`` behind the newest is forgotten.

    Parameters
    ----------
    kind : {"command", "sample"}
    initial : float
        Value before any sample [input units].
    keep_ns : int
        History kept behind the newest sample [ns].
    """

    def __init__(self, kind: InputKind, initial: float = 0.0, keep_ns: int = 10**10) -> None:
        self._strict = _check_kind(kind)
        self.initial = float(initial)
        self._keep = int(keep_ns)
        self._t: list[int] = []
        self._v: list[float] = []

    @property
    def count(self) -> int:
        """Values currently held."""
        return len(self._t)

    @property
    def newest_stamp(self) -> int | None:
        """Stamp of the newest value [ns], None before the first."""
        return self._t[-1] if self._t else None

    def push(self, stamp_ns: int, value: float) -> bool:
        """Add a value; False (and nothing added) if older than the newest."""
        if self._t and stamp_ns < self._t[-1]:
            return False
        self._t.append(int(stamp_ns))
        self._v.append(float(value))
        if len(self._t) > 64 and self._t[0] < stamp_ns - self._keep:
            cut = bisect.bisect_left(self._t, stamp_ns - self._keep) - 1
            if cut > 0:
                del self._t[:cut], self._v[:cut]
        return True

    def covers(self, t_ns: int, previous_ns: int | None) -> bool:
        """Whether the input of the sample stamped ``t_ns`` has arrived.

        A sample-stamped stream has it once a value stamped at or after ``t_ns`` came. A
        command stream has it once the command answering the previous sample
        (``previous_ns``; None for the first sample, which takes ``initial``) came: the
        next command answers this sample and acts after it.
        """
        newest = self.newest_stamp
        if self._strict:
            return previous_ns is None or (newest is not None and newest >= previous_ns)
        return newest is not None and newest >= t_ns

    def value_at(self, t_ns: int) -> float:
        """The input of the sample stamped ``t_ns`` [ns]."""
        find = bisect.bisect_left if self._strict else bisect.bisect_right
        i = find(self._t, t_ns)
        return self._v[i - 1] if i > 0 else self.initial

    def clear(self) -> None:
        """Forget every value (a new time line: the source restarted)."""
        self._t.clear()
        self._v.clear()


class TimeLine:
    """Which stamps belong to a stream's time line.

    A stamp is on the line when it is newer than the newest one accepted, and not more than
    ``jump_ns`` newer. Anything else is dropped, so one forged or stale stamp changes
    nothing; but ``confirm`` such stamps in a row that lie on a line of their own (each newer
    than the one before by at most ``jump_ns``) start a new line: the source restarted, or
    the old line was the forged one.

    Parameters
    ----------
    jump_ns : int
        A stamp more than this ahead of the newest is not on the line [ns].
    confirm : int
        Off-line stamps in a row, on a line of their own, that start a new line.
    """

    def __init__(self, jump_ns: int, confirm: int, newest: int | None = None) -> None:
        self.jump_ns = int(jump_ns)
        self._confirm = max(1, int(confirm))
        self.newest = newest
        self._candidate: int | None = None
        self._count = 0

    def on_line(self, stamp: int) -> bool:
        """Whether ``stamp`` lies on the line (without accepting it)."""
        return self.newest is None or self.newest < stamp <= self.newest + self.jump_ns

    def check(self, stamp: int) -> str:
        """``"ok"``, ``"new_timeline"`` (accepted, and a restart), ``"old_stamp"`` or
        ``"future_stamp"`` (dropped)."""
        if self.newest is None or self.newest < stamp <= self.newest + self.jump_ns:
            self.newest, self._candidate, self._count = stamp, None, 0
            return "ok"
        c = self._candidate
        self._count = self._count + 1 if c is not None and c < stamp <= c + self.jump_ns else 1
        self._candidate = stamp
        if self._count >= self._confirm:
            self.newest, self._candidate, self._count = stamp, None, 0
            return "new_timeline"
        return "old_stamp" if stamp <= self.newest else "future_stamp"
