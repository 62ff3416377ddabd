"""Identification records: one gap-free experiment on a uniform grid, from arrays or a bag.

Alignment (docs/conventions.md; ``source["input_delay"] = 1``): the model input of sample k
is the input over the step that ends at it, ``[t_(k-1), t_k)``,

    u[k] = [k_T V[k]^2, F_ext[k]],

with ``F_ext[k]`` the truth's mean external force of sample k and ``V[k]`` its applied voltage
or the last /evie/pump_cmd stamped before t_k (``evie_model.timebase``); the outputs
``y[k] = [h, w, Fg, Fd](t_k)`` are /evie/truth at t_k (whose ground force is computed with that
same voltage, so ``D`` carries the instantaneous jet response).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evie_estimator.errors import DataShapeError, DataTooShortError, IdentificationError
from evie_model.lifted import OUTPUTS
from evie_ros_common.robot import K_THRUST

__all__ = [
    "TRUTH_TOPIC",
    "PUMP_TOPIC",
    "STATE_TOPIC",
    "DEFAULT_K_THRUST",
    "Record",
    "records_from_arrays",
    "read_bag",
    "measurements_at",
    "resample",
    "split_holdout",
]

TRUTH_TOPIC = "/evie/truth"
PUMP_TOPIC = "/evie/pump_cmd"
STATE_TOPIC = "/evie/state"
#: Pump thrust coefficient k_T [N/V^2] of the simulator's default plant (docs/design.md).
DEFAULT_K_THRUST = K_THRUST
_GAP_FACTOR = 1.5  # a stamp step above this many sample periods splits a record
#: t, voltage, external force, y and measured (or None) of ``records_from_arrays``.
_SampleArrays = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]


@dataclass(frozen=True, eq=False)
class Record:
    """One gap-free experiment on a uniform time grid.

    Attributes
    ----------
    t : ndarray, shape (N,)
        Sample times [s].
    u : ndarray, shape (N, 2)
        ``[thrust, external_force]`` in effect before each sample [N].
    y : ndarray, shape (N, 4)
        ``[height, velocity, ground_force, drag_force]`` [m, m/s, N, N].
    name : str
        Where it came from (file and segment).
    voltage : ndarray, shape (N,)
        Pump voltage in effect before each sample [V] (for the report).
    measured : ndarray, shape (N, 2), or None
        ``[height, velocity]`` as the robot's sensors gave them at each sample (the bag's
        /evie/state, with the sensor's noise; NaN where no reading had arrived) [m, m/s]:
        what the observer node is fed, and so what validation feeds it. None when the data
        have no measurements (validation then feeds the true h, w and says so).
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    name: str
    voltage: np.ndarray
    measured: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def dt(self) -> float:
        """Median sample period [s]."""
        return float(np.median(np.diff(self.t))) if len(self) > 1 else math.nan

    def part(self, start: int, stop: int | None, suffix: str) -> Record:
        """Samples ``start:stop`` as a new record named ``name + suffix``."""
        sl = slice(start, stop)
        meas = None if self.measured is None else self.measured[sl]
        return Record(self.t[sl], self.u[sl], self.y[sl], self.name + suffix, self.voltage[sl],
                      meas)

    @property
    def observed(self) -> np.ndarray:
        """What an observer is fed: ``measured``, or the true h, w when there is none."""
        return self.y[:, :2] if self.measured is None else self.measured


def records_from_arrays(
    t: np.ndarray,
    voltage: np.ndarray,
    external_force: np.ndarray,
    y: np.ndarray,
    *,
    k_thrust: float = DEFAULT_K_THRUST,
    name: str = "arrays",
    measured: np.ndarray | None = None,
) -> list[Record]:
    """Records from sample-indexed arrays, split wherever the time step jumps.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times [s], increasing.
    voltage : ndarray, shape (N,)
        Pump voltage of each sample [V]: over the step that ends at it (NaN where unknown,
        e.g. before the first command; such leading samples are dropped).
    external_force : ndarray, shape (N,)
        External force of each sample [N]: the mean over the step that ends at it.
    y : ndarray, shape (N, 4)
        Outputs at each sample.
    k_thrust : float
        k_T [N/V^2] in ``thrust = k_T V^2``.
    measured : ndarray, shape (N, 2), optional
        The sensors' height and velocity at each sample (``Record.measured``).
    """
    t, voltage, fe, y, measured = _checked_arrays(t, voltage, external_force, y, k_thrust,
                                                  measured)
    t, voltage, fe, y, measured = _from_known_voltage(t, voltage, fe, y, measured, name)
    bounds = _segment_bounds(t, name)
    u = np.column_stack([k_thrust * voltage**2, fe])
    out = []
    for s, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        if b - a < 3:
            continue
        label = name if len(bounds) == 2 else f"{name}[{s}]"
        meas = None if measured is None else measured[a:b]
        out.append(Record(t[a:b], u[a:b], y[a:b], label, voltage[a:b], meas))
    return out


def _checked_arrays(t: np.ndarray, voltage: np.ndarray, external_force: np.ndarray,
                    y: np.ndarray, k_thrust: float, measured: np.ndarray | None
                    ) -> _SampleArrays:
    """The arrays of ``records_from_arrays`` as floats, their shapes and k_T checked."""
    t = np.asarray(t, dtype=float)
    voltage = np.asarray(voltage, dtype=float)
    fe = np.asarray(external_force, dtype=float)
    y = np.asarray(y, dtype=float)
    n = t.shape[0]
    if voltage.shape != (n,) or fe.shape != (n,) or y.shape != (n, len(OUTPUTS)):
        raise DataShapeError(
            f"t {t.shape}, voltage {voltage.shape}, external_force {fe.shape} and y {y.shape} "
            f"must be (N,), (N,), (N,) and (N, {len(OUTPUTS)})"
        )
    if not (math.isfinite(k_thrust) and k_thrust > 0):
        raise IdentificationError(f"k_thrust must be > 0 N/V^2, got {k_thrust}")
    if measured is not None:
        measured = np.asarray(measured, dtype=float)
        if measured.shape != (n, 2):
            raise DataShapeError(f"measured {measured.shape} must be ({n}, 2)")
    return t, voltage, fe, y, measured


def _from_known_voltage(t: np.ndarray, voltage: np.ndarray, fe: np.ndarray, y: np.ndarray,
                        measured: np.ndarray | None, name: str) -> _SampleArrays:
    """The samples from the first one with a known voltage on (at least 3 of them)."""
    known = np.isfinite(voltage)
    first = int(np.argmax(known)) if known.any() else t.shape[0]
    t, voltage, fe, y = t[first:], voltage[first:], fe[first:], y[first:]
    if measured is not None:
        measured = measured[first:]
    n = t.shape[0]
    if n < 3:
        raise DataTooShortError(f"{name}: {n} samples with a known voltage; record longer runs")
    return t, voltage, fe, y, measured


def _segment_bounds(t: np.ndarray, name: str) -> list[int]:
    """Start indices of the gap-free segments of ``t`` (increasing), then its length."""
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0))
        raise DataShapeError(f"{name}: sample times do not increase at sample {k + 1} "
                             f"({t[k]:.6f} s then {t[k + 1]:.6f} s)")
    period = float(np.median(steps))
    cuts = np.flatnonzero(steps > _GAP_FACTOR * period) + 1
    return [0, *cuts.tolist(), t.shape[0]]


def read_bag(
    path: str | Path,
    *,
    k_thrust: float = DEFAULT_K_THRUST,
    voltage_from: str = "command",
    accept_damaged: bool = False,
    namespace: str | None = None,
) -> list[Record]:
    """Records of one bag: /evie/truth outputs and external force, /evie/pump_cmd voltage.

    Parameters
    ----------
    path : str or Path
        A rosbag2 MCAP bag with ``/evie/truth`` (and ``/evie/pump_cmd``).
    k_thrust : float
        k_T [N/V^2].
    voltage_from : {"command", "applied"}
        ``command``: the last ``/evie/pump_cmd`` stamped strictly before each truth sample
        (what the observer and controller know on the robot); ``applied``: the truth's
        ``pump_voltage`` (after the simulator's limits).
    accept_damaged : bool
        Identify from what a truncated or damaged bag still holds (refused otherwise).
    namespace : str, optional
        The robot to read (its topics ``/NS/evie/...``); default: the bag's only robot.

    Raises
    ------
    evie_bag.BagError
        Missing or unreadable bag, missing topic; a damaged bag without ``accept_damaged``
        (the message says what was recovered).
    DataTooShortError
        No truth sample has a command before it.
    """
    arrays = _bag_arrays(path, voltage_from, accept_damaged, namespace)
    truth = arrays[TRUTH_TOPIC]
    y = np.column_stack([truth[name] for name in OUTPUTS])
    volts = _sample_voltages(arrays, voltage_from, path)
    measured = None
    if STATE_TOPIC in arrays:
        measured = measurements_at(truth.stamp_ns, arrays[STATE_TOPIC])
    return records_from_arrays(truth.time("stamp"), volts, truth["external_force"], y,
                               k_thrust=k_thrust, name=Path(path).name, measured=measured)


def _bag_arrays(path: str | Path, voltage_from: str, accept_damaged: bool,
                namespace: str | None = None):
    """The ``evie_bag.BagArrays`` of the topics ``read_bag`` reads, refused when damaged."""
    from evie_estimator.bags import read_robot_arrays

    if voltage_from not in ("command", "applied"):
        raise IdentificationError(
            f"voltage_from must be 'command' or 'applied', got {voltage_from!r}"
        )
    from evie_bag import TopicNotFoundError

    topics = [TRUTH_TOPIC] + ([PUMP_TOPIC] if voltage_from == "command" else [])
    try:
        arrays = read_robot_arrays(path, [*topics, STATE_TOPIC], namespace)
    except TopicNotFoundError:  # a bag without the sensors' stream: validated on truth
        arrays = read_robot_arrays(path, topics, namespace)
    if not arrays.complete and not accept_damaged:
        from evie_bag import BagDamagedError

        raise BagDamagedError(f"{arrays.report.line()}; --accept-damaged identifies from "
                              f"what it holds")
    return arrays


def _sample_voltages(arrays, voltage_from: str, path: str | Path) -> np.ndarray:
    """The pump voltage of each truth sample: the last command before it, or the applied."""
    from evie_model.timebase import inputs_into_samples

    truth = arrays[TRUTH_TOPIC]
    if voltage_from == "command":
        cmd = arrays[PUMP_TOPIC]
        volts = inputs_into_samples(truth.stamp_ns, cmd.stamp_ns, cmd["voltage"], "command")
        if not np.any(np.isfinite(volts)):
            raise DataTooShortError(
                f"{path}: no {TRUTH_TOPIC} sample has a {PUMP_TOPIC} command before it"
            )
        return volts
    return truth["pump_voltage"]


def measurements_at(sample_ns: np.ndarray, state) -> np.ndarray:
    """The /evie/state reading of each truth sample: the one stamped at the sample [m, m/s].

    The sensor stamps a reading with the time of its physical sample (docs/conventions.md),
    so the reading of sample k is the one whose stamp equals t_k (to 1 us); a sample with
    none (a sensor slower than the truth, or a dropped message) is NaN, which the observer
    predicts through, as the node does.

    Parameters
    ----------
    sample_ns : ndarray of int, shape (N,)
        Truth stamps [ns].
    state : evie_bag.TopicArrays
        The bag's /evie/state.
    """
    stamps = np.asarray(state.stamp_ns, dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    stamps = stamps[order]
    values = np.column_stack([state["height"], state["velocity"]])[order]
    out = np.full((len(sample_ns), 2), math.nan)
    if not len(stamps):
        return out
    idx = np.clip(np.searchsorted(stamps, sample_ns), 0, len(stamps) - 1)
    near = np.abs(stamps[idx] - np.asarray(sample_ns, dtype=np.int64)) <= 1000
    out[near] = values[idx[near]]
    return out


def resample(record: Record, dt: float) -> Record:
    """Put a record on the model's sample time ``dt`` [s].

    An integer ratio r = dt / record.dt (within 1 %) decimates: outputs through a zero-phase
    FIR anti-alias filter (``scipy.signal.decimate``), then every r-th sample; inputs are the
    mean of the r fine inputs in effect over each coarse interval. Any other ratio
    interpolates outputs linearly and holds inputs (zero order).
    """
    src = record.dt
    if not (math.isfinite(dt) and dt > 0):
        raise IdentificationError(f"dt must be > 0 s, got {dt}")
    ratio = dt / src
    r = int(round(ratio))
    if r == 1 and abs(ratio - 1) < 0.01:
        return record
    if r >= 2 and abs(ratio - r) < 0.01 * r:
        from scipy.signal import decimate  # 1 s to import: only when a record is decimated

        n = (len(record) - 1) // r  # coarse samples after the first
        if n < 2:
            raise DataTooShortError(f"{record.name}: too short to decimate by {r}")
        stop = n * r + 1
        y = decimate(record.y[:stop], r, axis=0, ftype="fir", zero_phase=True)
        u = np.vstack([record.u[:1], record.u[1:stop].reshape(n, r, -1).mean(axis=1)])
        v = np.concatenate([record.voltage[:1], record.voltage[1:stop].reshape(n, r).mean(1)])
        # The observer node at dt reads the sensor's sample at each of its ticks, unfiltered.
        meas = None if record.measured is None else record.measured[:stop:r]
        return Record(record.t[:stop:r], u, y[: n + 1], record.name, v, meas)
    grid = np.arange(record.t[0], record.t[-1] + 1e-12, dt)
    y = np.column_stack([np.interp(grid, record.t, record.y[:, k]) for k in range(4)])
    idx = np.clip(np.searchsorted(record.t, grid, side="right") - 1, 0, len(record) - 1)
    meas = None if record.measured is None else record.measured[idx]
    return Record(grid, record.u[idx], y, record.name, record.voltage[idx], meas)


def split_holdout(
    records: Sequence[Record], fraction: float
) -> tuple[list[Record], list[Record]]:
    """Hold out the last ``fraction`` of every record for validation."""
    if not 0.0 < fraction < 1.0:
        raise IdentificationError(f"holdout fraction must be in (0, 1), got {fraction}")
    est, val = [], []
    for rec in records:
        cut = int(round(len(rec) * (1.0 - fraction)))
        est.append(rec.part(0, cut, ""))
        val.append(rec.part(cut, None, " (held out)"))
    return est, val

