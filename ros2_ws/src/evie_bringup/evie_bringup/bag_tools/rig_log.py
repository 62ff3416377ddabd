"""Rig logs: a laboratory run as a CSV table, one row per sample, and its place on the time base.

A rig log is what ``import`` reads and ``export --rig-log`` writes. A header row names the
columns, each with its unit in brackets (``height [mm]``); a column without a unit is in SI.
Lines starting with ``#`` are comments; other columns are ignored. Values are converted to SI.

==================  =============  ==========================================================
column              units          sample k holds (docs/conventions.md)
==================  =============  ==========================================================
``time``            s, ms          t_k, increasing, not negative (the bag's header stamps)
``height``          m, mm          the gap at t_k
``velocity``        m/s, mm/s      dh/dt at t_k; derived from height when the log lacks it
``pump_voltage``    V              the command applied from t_k on, over [t_k, t_(k+1))
``ground_force``    N              Fg at t_k (a load cell)
``drag_force``      N              Fd at t_k
``external_force``  N              the mean over the interval that ends at t_k,
                                   [t_(k-1), t_k); 0 when the log lacks it (nothing pushed)
==================  =============  ==========================================================

So a row's ``pump_voltage`` becomes the ``/evie/pump_cmd`` stamped t_k and the truth's
``pump_voltage`` (and ``jet_force = k_T V^2``) of the next sample, k + 1; the first sample's
applied voltage, from before the log began, is unknown (NaN). ``external_force`` is the
truth's own ``external_force`` of sample k. Identification needs ``height``, ``velocity``,
``ground_force``, ``drag_force`` and ``pump_voltage``, so all but ``velocity`` are required
unless missing ones are allowed (then they are NaN, and without ``pump_voltage`` there are no
commands).

``export --rig-log`` writes a bag's ``/evie/truth`` and ``/evie/pump_cmd`` in this form (the
voltage of row k is the last command stamped at or before t_k), so ``export`` then ``import``
gives back the arrays ``identify`` reads, exactly when commands are stamped at samples (as
the simulator's drivers and the controller stamp them).
"""

from __future__ import annotations

import csv
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from evie_bringup.errors import RigLogError
from evie_model.timebase import inputs_into_samples
from evie_ros_common.errors import FileRefusedError
from evie_ros_common.files import check_file
from evie_ros_common.param_table import quote

__all__ = [
    "MAX_LOG_BYTES",
    "COLUMNS",
    "IDENTIFY_COLUMNS",
    "VELOCITY_FILTERS",
    "BagSamples",
    "RigLog",
    "bag_samples",
    "derive_velocity",
    "read_rig_log",
    "rig_log_columns",
    "velocity_filter_name",
    "write_rig_log",
]

#: Columns of a rig log in the order ``export --rig-log`` writes them: name -> SI unit.
COLUMNS = {
    "time": "s",
    "height": "m",
    "velocity": "m/s",
    "pump_voltage": "V",
    "ground_force": "N",
    "drag_force": "N",
    "external_force": "N",
}
#: Columns identification needs from the log (velocity can be derived from height).
IDENTIFY_COLUMNS = ("height", "pump_voltage", "ground_force", "drag_force")
#: Filters that derive velocity from height.
VELOCITY_FILTERS = ("savgol", "central")
#: Polynomial order of the Savitzky-Golay filter (a local parabola: its slope is unbiased for
#: motion of constant acceleration over the window).
SAVGOL_ORDER = 2

#: Largest rig log read [bytes]: 4 million rows of six columns (11 hours at 100 Hz); a larger
#: file is refused before it is opened, as a FIFO or a device is.
MAX_LOG_BYTES = 256 * 1024 * 1024
# Columns that must hold a number in every row: the time and what the sensors measured (the
# velocity is derived from the height). A NaN elsewhere is a value the rig did not have (a
# voltage before the first command, a force not measured); inf is never a measurement.
_MEASURED = ("time", "height", "velocity")
# Accepted units of each column: unit -> factor to SI. Time goes straight to nanoseconds.
_UNITS: dict[str, dict[str, float]] = {
    "time": {"s": 1e9, "ms": 1e6},
    "height": {"m": 1.0, "mm": 1e-3},
    "velocity": {"m/s": 1.0, "mm/s": 1e-3},
    "pump_voltage": {"V": 1.0},
    "ground_force": {"N": 1.0},
    "drag_force": {"N": 1.0},
    "external_force": {"N": 1.0},
}
_HEADER_CELL = re.compile(r"^\s*([^\[\]]*?)\s*(?:\[([^\]]*)\])?\s*$")
# Steps may vary this much (relative to the median step) for the Savitzky-Golay filter,
# which assumes evenly spaced samples.
_EVEN_STEPS = 0.01


@dataclass(frozen=True)
class RigLog:
    """A rig log read and converted to SI.

    Attributes
    ----------
    path : str
        The file.
    stamp_ns : ndarray of int64, shape (N,)
        Sample times t_k [ns].
    columns : dict of str to ndarray
        The log's other known columns in SI (``height`` [m], ...), float64, shape (N,).
    units : dict of str to str
        Each known column's unit as the header gave it ("" when it gave none).
    ignored : list of str
        Header cells that are not rig log columns.
    """

    path: str
    stamp_ns: np.ndarray
    columns: dict[str, np.ndarray]
    units: dict[str, str]
    ignored: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def t(self) -> np.ndarray:
        """Sample times [s]."""
        return self.stamp_ns / 1e9


def _fail(path: str, line: int, column: str | None, text: str) -> RigLogError:
    where = f"line {line}" + (f", column '{column}'" if column else "")
    return RigLogError(f"{path}: {where}: {text}")


def _header(path: str, line: int, cells: list[str]) -> tuple[dict[str, int], dict[str, str],
                                                               list[str]]:
    """Column positions, units as given, and the ignored cells of the header row."""
    index: dict[str, int] = {}
    units: dict[str, str] = {}
    ignored: list[str] = []
    for i, cell in enumerate(cells):
        match = _HEADER_CELL.match(cell)
        name, unit = (match.group(1), match.group(2)) if match else (cell.strip(), None)
        if name not in _UNITS:
            ignored.append(cell.strip())
            continue
        if name in index:
            raise _fail(path, line, name, f"appears twice (cells {index[name] + 1} and {i + 1})")
        unit = "" if unit is None else unit.strip()
        accepted = _UNITS[name]
        if unit and unit not in accepted:
            raise _fail(path, line, name, f"unknown unit '{unit}' (accepted: "
                                          f"{', '.join(accepted)})")
        index[name], units[name] = i, unit
    return index, units, ignored


def read_rig_log(path: str | os.PathLike[str], *, allow_missing: bool = False) -> RigLog:
    """Read and check a rig log (see the module notes for its columns and units).

    Parameters
    ----------
    path : str or os.PathLike
        A CSV file (comma separated, UTF-8, with a header row).
    allow_missing : bool
        Accept a log without ``pump_voltage``, ``ground_force`` or ``drag_force``; only
        ``time`` and ``height`` are required then.

    Raises
    ------
    RigLogError
        One line naming the file, and the line and column: a missing column, an unknown
        unit, an empty or non-numeric cell, a row of the wrong length, a time that is
        negative, not finite or does not increase, or a log without samples.
    """
    path = os.fspath(path)
    rows = _read_rows(path)
    if not rows:
        raise RigLogError(f"{path}: no header row (the log is empty)")
    header_line, header = rows[0]
    index, units, ignored = _header(path, header_line, header)
    _check_required(path, header_line, header, index, allow_missing)
    body = rows[1:]
    if not body:
        raise RigLogError(f"{path}: no samples after the header (line {header_line})")
    values = _values(path, len(header), index, body)
    stamp_ns = _stamps(path, values.pop("time"), units["time"], [line for line, _ in body])
    columns = {name: v * _UNITS[name][units[name] or COLUMNS[name]]
               for name, v in values.items()}
    return RigLog(path, stamp_ns, columns, units, ignored)


def _check_required(path: str, header_line: int, header: list[str], index: dict[str, int],
                    allow_missing: bool) -> None:
    """Refuse a header without a column the log needs (the first one missing is named)."""
    required = ["time", "height"] + ([] if allow_missing else
                                     [c for c in IDENTIFY_COLUMNS if c != "height"])
    missing = [c for c in required if c not in index]
    if missing:
        name = missing[0]
        hint = (" (identify needs it; --allow-missing imports a log without it)"
                if name in IDENTIFY_COLUMNS[1:] else "")
        raise _fail(path, header_line, name, f"missing from the header{hint}; columns "
                    f"found: {', '.join(c.strip() for c in header) or 'none'}")


def _values(path: str, width: int, index: dict[str, int],
            body: list[tuple[int, list[str]]]) -> dict[str, np.ndarray]:
    """The known columns' numbers as given (not yet SI), every cell checked."""
    values = {name: np.empty(len(body)) for name in index}
    for k, (line, cells) in enumerate(body):
        if len(cells) != width:
            raise _fail(path, line, None, f"{len(cells)} cells, the header has {width}")
        for name, i in index.items():
            cell = cells[i].strip()
            if not cell:
                raise _fail(path, line, name, "empty cell")
            try:
                values[name][k] = float(cell)
            except ValueError:
                raise _fail(path, line, name, f"{quote(cell)} is not a number") from None
            v = values[name][k]
            if math.isinf(v) or (math.isnan(v) and name in _MEASURED):
                raise _fail(path, line, name, f"{quote(cell)} is not a finite number")
    return values


def _stamps(path: str, raw_t: np.ndarray, unit: str, lines: list[int]) -> np.ndarray:
    """The sample times [ns] from the ``time`` column, checked to be >= 0 and increasing."""
    bad = np.flatnonzero(~np.isfinite(raw_t) | (raw_t < 0))
    if bad.size:
        k = int(bad[0])
        raise _fail(path, lines[k], "time", f"{float(raw_t[k])!r} is not a time >= 0")
    unit_t = unit or COLUMNS["time"]
    stamp_ns = np.rint(raw_t * _UNITS["time"][unit_t]).astype(np.int64)
    bad = np.flatnonzero(np.diff(stamp_ns) <= 0)
    if bad.size:
        k = int(bad[0])
        raise _fail(path, lines[k + 1], "time",
                    f"{float(raw_t[k + 1])!r} {unit_t} does not increase (the row before has "
                    f"{float(raw_t[k])!r} {unit_t})")
    return stamp_ns


def _read_rows(path: str) -> list[tuple[int, list[str]]]:
    """The rows of the file at ``path`` (``_rows``), after the file itself is checked: a
    directory, a FIFO (which would block), a device (which never ends) or a file over
    ``MAX_LOG_BYTES`` is refused before it is opened."""
    if os.path.isdir(path):
        raise RigLogError(f"{path} is a directory, not a rig log")
    if not os.path.exists(path):
        raise RigLogError(f"{path} does not exist")
    try:
        check_file(path, MAX_LOG_BYTES, "rig log")
    except FileRefusedError as err:
        raise RigLogError(str(err)) from None
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            return _rows(path, f)
    except FileNotFoundError:
        raise RigLogError(f"{path} does not exist") from None
    except UnicodeDecodeError as err:
        raise RigLogError(f"{path} is not a UTF-8 text file ({err.reason} at byte "
                          f"{err.start:,})") from None
    except OSError as err:
        raise RigLogError(f"cannot read {path}: {err.strerror}") from None
    except csv.Error as err:
        raise RigLogError(f"{path} is not a CSV file ({err})") from None


def _rows(path: str, f) -> list[tuple[int, list[str]]]:
    """(line number, cells) of every row that is not blank or a ``#`` comment."""
    reader = csv.reader(f)
    out = []
    start = 1
    for cells in reader:
        line, start = start, reader.line_num + 1
        if not cells or not "".join(cells).strip() or cells[0].lstrip().startswith("#"):
            continue
        out.append((line, cells))
    return out


def velocity_filter_name(method: str, window: int) -> str:
    """How velocity is derived from height, in words (for ``--help`` and the bag's metadata)."""
    if method == "savgol":
        return (f"Savitzky-Golay derivative (scipy.signal.savgol_filter, window {window} "
                f"samples, polynomial order {SAVGOL_ORDER}, mode interp)")
    return "central difference (numpy.gradient on the sample times, one-sided at the ends)"


def derive_velocity(t: np.ndarray, height: np.ndarray, method: str = "savgol",
                    window: int = 9) -> np.ndarray:
    """dh/dt [m/s] at each sample from height [m] at times t [s].

    ``savgol``: the slope at t_k of the least-squares parabola through the ``window``
    samples centred on k (``scipy.signal.savgol_filter`` with ``deriv=1``; the ends use the
    parabola of the first and last window). It needs evenly spaced samples and smooths
    sensor noise without lag. ``central``: ``(h[k+1] - h[k-1]) / (t[k+1] - t[k-1])`` on any
    grid (``numpy.gradient``), which amplifies noise more.

    Raises
    ------
    RigLogError
        A window that is even, below 3 or longer than the log, uneven steps for ``savgol``,
        or fewer than two samples.
    """
    from scipy.signal import savgol_filter

    n = int(t.shape[0])
    if n < 2:
        raise RigLogError(f"{n} sample: velocity cannot be derived from height (need 2 or more)")
    if method == "central":
        return np.gradient(height, t)
    if method != "savgol":
        raise RigLogError(
            f"velocity filter {method!r} is not one of {', '.join(VELOCITY_FILTERS)}"
        )
    if window < SAVGOL_ORDER + 1 or window % 2 == 0:
        raise RigLogError(f"--window {window} must be odd and at least {SAVGOL_ORDER + 1}")
    if window > n:
        raise RigLogError(f"--window {window} is longer than the log ({n} samples)")
    steps = np.diff(t)
    step = float(np.median(steps))
    spread = float(np.max(np.abs(steps - step))) / step
    if spread > _EVEN_STEPS:
        raise RigLogError(
            f"the Savitzky-Golay filter needs evenly spaced samples; the time steps vary by "
            f"up to {100 * spread:.1f} % of {step * 1e3:.3g} ms (use --velocity-filter central)"
        )
    return savgol_filter(height, window, SAVGOL_ORDER, deriv=1, delta=step, mode="interp")


@dataclass(frozen=True)
class BagSamples:
    """A rig log on the project's time base: what each topic of the bag holds at sample k.

    All arrays have shape (N,); forces [N], voltages [V], heights [m], velocities [m/s].
    ``pump_voltage`` and ``jet_force`` are the truth's (applied over [t_(k-1), t_k)),
    ``command`` the ``/evie/pump_cmd`` stamped t_k (NaN: none). ``notes`` says where each
    truth field came from (the bag's ``custom_data``).
    """

    stamp_ns: np.ndarray
    height: np.ndarray
    velocity: np.ndarray
    ground_force: np.ndarray
    drag_force: np.ndarray
    external_force: np.ndarray
    pump_voltage: np.ndarray
    jet_force: np.ndarray
    command: np.ndarray
    notes: dict[str, str]


def bag_samples(log: RigLog, *, k_thrust: float, velocity_filter: str = "savgol",
                window: int = 9) -> BagSamples:
    """Put a rig log on the project's time base (see the module notes).

    Parameters
    ----------
    log : RigLog
        From :func:`read_rig_log`.
    k_thrust : float
        k_T [N/V^2] for the truth's ``jet_force = k_T V^2``.
    velocity_filter, window : str, int
        How velocity is derived when the log has none (:func:`derive_velocity`).
    """
    n = len(log)
    cols = log.columns
    nan = np.full(n, math.nan)
    notes = {"rig_log": os.path.basename(log.path),
             "rig_log_units": ", ".join(f"{c} [{u}]" if u else f"{c} (no unit: {COLUMNS[c]})"
                                        for c, u in log.units.items())}
    if "velocity" in cols:
        velocity = cols["velocity"]
        notes["velocity"] = "from the log"
    else:
        velocity = derive_velocity(log.t, cols["height"], velocity_filter, window)
        notes["velocity"] = "derived from height: " + velocity_filter_name(velocity_filter, window)
    for name in ("ground_force", "drag_force"):
        notes[name] = "from the log" if name in cols else "not in the log: NaN"
    if "external_force" in cols:
        external = cols["external_force"]
        notes["external_force"] = "from the log (mean over the interval ending at the sample)"
    else:
        external = np.zeros(n)
        notes["external_force"] = "not in the log: 0 N assumed (nothing pushed)"
    command = cols.get("pump_voltage", nan)
    applied = inputs_into_samples(log.stamp_ns, log.stamp_ns, command, "command")
    notes["pump_voltage"] = ("row k's voltage is /evie/pump_cmd stamped t_k and the truth's "
                             "pump_voltage of sample k + 1 (NaN for the first sample)"
                             if "pump_voltage" in cols else "not in the log: no /evie/pump_cmd")
    notes["jet_force"] = f"k_T V^2 with k_T = {k_thrust:g} N/V^2"
    notes["contact_force, net_weight"] = "not measured: NaN"
    return BagSamples(
        stamp_ns=log.stamp_ns, height=cols["height"], velocity=velocity,
        ground_force=cols.get("ground_force", nan), drag_force=cols.get("drag_force", nan),
        external_force=external, pump_voltage=applied, jet_force=k_thrust * applied ** 2,
        command=command, notes=notes,
    )


def rig_log_columns(truth: Mapping[str, np.ndarray], truth_stamp_ns: np.ndarray,
                    command: np.ndarray, command_stamp_ns: np.ndarray) -> dict[str, np.ndarray]:
    """A bag's samples as rig log columns (SI, in :data:`COLUMNS` order).

    Parameters
    ----------
    truth : mapping of str to ndarray
        ``/evie/truth`` fields (``height``, ``velocity``, ``ground_force``, ``drag_force``,
        ``external_force``), one entry per message.
    truth_stamp_ns : ndarray of int64
        Their header stamps [ns]. A repeated stamp (a republished sample) is kept once.
    command, command_stamp_ns : ndarray
        ``/evie/pump_cmd`` voltages [V] and stamps [ns]; a row's ``pump_voltage`` is the last
        command stamped at or before its time (NaN before the first).

    Returns
    -------
    dict of str to ndarray
        ``time`` [s] and the other columns, one row per distinct truth stamp, by time.
    """
    order = np.argsort(truth_stamp_ns, kind="stable")
    stamps = truth_stamp_ns[order]
    first = np.concatenate([[True], np.diff(stamps) > 0])
    rows = order[first]
    stamps = stamps[first]
    # the command in effect from t_k on: the last one stamped at or before t_k, which is how
    # timebase treats a stream that is stamped like the samples
    volts = inputs_into_samples(stamps, command_stamp_ns, command, "sample")
    out = {"time": stamps / 1e9}
    for name in COLUMNS:
        if name == "pump_voltage":
            out[name] = volts
        elif name != "time":
            out[name] = np.asarray(truth[name], dtype=float)[rows]
    return out


def write_rig_log(path: str | os.PathLike[str], columns: Mapping[str, np.ndarray],
                  height: np.ndarray, *, header: str = "") -> int:
    """Write a rig log as a laboratory rig logs a run (what ``read_rig_log`` reads).

    Columns ``time [s]``, ``height [mm]`` (to 0.1 um: the sensor's reading, ``height`` [m]),
    ``pump_voltage [V]`` and the forces [N] (to 0.1 mN) of ``columns``
    (``rig_log_columns``); no velocity (``import`` derives it). ``header`` lines (each
    starting with ``#``) come first. Returns the number of rows.
    """
    rows = len(columns["time"])
    with open(path, "w") as f:
        f.write(header)
        f.write("time [s],height [mm],pump_voltage [V],ground_force [N],drag_force [N],"
                "external_force [N]\n")
        for k in range(rows):
            f.write(f"{columns['time'][k]:.2f},{height[k] * 1e3:.4f},"
                    f"{columns['pump_voltage'][k]:.3f},{columns['ground_force'][k]:.4f},"
                    f"{columns['drag_force'][k]:.4f},{columns['external_force'][k]:.4f}\n")
    return rows
