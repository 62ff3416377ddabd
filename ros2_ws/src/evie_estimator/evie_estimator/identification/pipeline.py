"""Identification pipeline without ROS: bag -> aligned arrays -> models of every form -> fit.

Three forms from the same records: the lifted N4SID model with feedthrough D, the paper's
D = 0 form (both ``evie_estimator.models.lifted``), and the dictionary-lifted model
(``evie_estimator.identification.dictionary_fit``, EDMDc or N4SID on the outputs and the
observables).

Alignment (docs/conventions.md; ``source["input_delay"] = 1``): the model input of sample k
is the input over the step that ends at it, ``[t_(k-1), t_k)``,

    u[k] = [k_T V[k]^2, F_ext[k]],

with ``F_ext[k]`` the truth's mean external force of sample k and ``V[k]`` its applied voltage
or the last /evie/pump_cmd stamped before t_k (``evie_estimator.timebase``); the outputs
``y[k] = [h, w, Fg, Fd](t_k)`` are /evie/truth at t_k (whose ground force is computed with that
same voltage, so ``D`` carries the instantaneous jet response).
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from evie_estimator.errors import (
    DataShapeError,
    DataTooLongError,
    DataTooShortError,
    IdentificationError,
    UnstableModelError,
    WeakModelError,
)
from evie_estimator.identification.data_verdict import coverage, verdict
from evie_estimator.identification.dictionary_fit import (
    STABLE_RADIUS,
    dictionary_for,
    spectral_radius,
)
from evie_estimator.identification.dictionary_search import (
    N_RBF_GRID,
    RIDGE_GRID,
    Search,
    search_dictionary,
)
from evie_estimator.identification.n4sid import N4SIDResult, n4sid
from evie_estimator.identification.validation import (
    DEFAULT_FOLDS,
    HORIZON,
    SPREAD_LIMIT,
    Fold,
    cross_validate,
    evaluate,
    fold_scheme,
    make_folds,
    observer_feed,
)
from evie_estimator.models.dictionary_model import METHODS, DictionaryModel
from evie_estimator.models.lifted import INPUTS, OUTPUTS, LiftedModel, lift_identified
from evie_ros_common.robot import K_THRUST

__all__ = [
    "FORM_LABELS",
    "LIFTINGS",
    "TRUTH_TOPIC",
    "PUMP_TOPIC",
    "DEFAULT_K_THRUST",
    "Record",
    "Identification",
    "records_from_arrays",
    "read_bag",
    "resample",
    "split_holdout",
    "evaluate",
    "identify",
    "check_stability",
    "check_weak",
    "check_finite",
    "WEAK_FLOORS",
    "MAX_SAMPLES",
    "SPREAD_LIMIT",
    "format_report",
]

TRUTH_TOPIC = "/evie/truth"
PUMP_TOPIC = "/evie/pump_cmd"
STATE_TOPIC = "/evie/state"
#: Pump thrust coefficient k_T [N/V^2] of the simulator's default plant (docs/design.md).
DEFAULT_K_THRUST = K_THRUST
_GAP_FACTOR = 1.5  # a stamp step above this many sample periods splits a record
#: t, voltage, external force, y and measured (or None) of ``records_from_arrays``.
_SampleArrays = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]
#: Model forms ``identify`` can return: the dictionary-lifted model (default), the lifted
#: N4SID model with feedthrough, the paper's D = 0 form.
LIFTINGS: tuple[str, ...] = ("dictionary", "feedthrough", "paper")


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
    voltage_source: str = "command",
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
    voltage_source : {"command", "applied"}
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
    arrays = _bag_arrays(path, voltage_source, accept_damaged, namespace)
    truth = arrays[TRUTH_TOPIC]
    y = np.column_stack([truth[name] for name in OUTPUTS])
    volts = _sample_voltages(arrays, voltage_source, path)
    measured = None
    if STATE_TOPIC in arrays:
        measured = measurements_at(truth.stamp_ns, arrays[STATE_TOPIC])
    return records_from_arrays(truth.time("stamp"), volts, truth["external_force"], y,
                               k_thrust=k_thrust, name=Path(path).name, measured=measured)


def _bag_arrays(path: str | Path, voltage_source: str, accept_damaged: bool,
                namespace: str | None = None):
    """The ``evie_bag.BagArrays`` of the topics ``read_bag`` reads, refused when damaged."""
    from evie_estimator.bags import read_robot_arrays

    if voltage_source not in ("command", "applied"):
        raise IdentificationError(
            f"voltage_source must be 'command' or 'applied', got {voltage_source!r}"
        )
    from evie_bag import TopicNotFoundError

    topics = [TRUTH_TOPIC] + ([PUMP_TOPIC] if voltage_source == "command" else [])
    try:
        arrays = read_robot_arrays(path, [*topics, STATE_TOPIC], namespace)
    except TopicNotFoundError:  # a bag without the sensors' stream: validated on truth
        arrays = read_robot_arrays(path, topics, namespace)
    if not arrays.complete and not accept_damaged:
        from evie_bag import BagDamagedError

        raise BagDamagedError(f"{arrays.report.line()}; --accept-damaged identifies from "
                              f"what it holds")
    return arrays


def _sample_voltages(arrays, voltage_source: str, path: str | Path) -> np.ndarray:
    """The pump voltage of each truth sample: the last command before it, or the applied."""
    from evie_estimator.timebase import inputs_into_samples

    truth = arrays[TRUTH_TOPIC]
    if voltage_source == "command":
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
    from scipy.signal import decimate

    src = record.dt
    if not (math.isfinite(dt) and dt > 0):
        raise IdentificationError(f"dt must be > 0 s, got {dt}")
    ratio = dt / src
    r = int(round(ratio))
    if r == 1 and abs(ratio - 1) < 0.01:
        return record
    if r >= 2 and abs(ratio - r) < 0.01 * r:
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


@dataclass(frozen=True, eq=False)
class Identification:
    """What :func:`identify` produced: the model to save and what the report shows.

    ``model`` is the requested form (``lifting``) with its ``fit`` and ``source``;
    ``exact_*``, ``paper_*`` and ``dictionary_*`` are the three forms, all identified,
    with their validation figures (``evie_estimator.identification.validation``). ``estimation``
    holds the records the models were fitted on, ``validation`` every held-out part; ``search`` the
    dictionary grid (None when the dictionary was given); ``verdict`` the data verdict's
    lines; ``notes`` the one-line notices (a stabilised fit, an unstable carried form).
    """

    model: LiftedModel | DictionaryModel
    exact_model: LiftedModel
    exact_result: N4SIDResult
    exact_fit: dict
    paper_model: LiftedModel
    paper_result: N4SIDResult
    paper_fit: dict
    estimation: tuple[Record, ...]
    validation: tuple[Record, ...]
    source: dict = field(default_factory=dict)
    dictionary_model: DictionaryModel | None = None
    dictionary_fit: dict = field(default_factory=dict)
    lifting: str = "feedthrough"
    search: Search | None = None
    verdict: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    @property
    def result(self) -> N4SIDResult:
        """The N4SID result of the lifted form behind ``model`` (the feedthrough one for the
        dictionary form)."""
        return self.paper_result if self.lifting == "paper" else self.exact_result

    @property
    def forms(self) -> dict[str, tuple[LiftedModel | DictionaryModel, dict]]:
        """Every identified form and its validation fit, keyed by ``LIFTINGS`` names."""
        out = {"dictionary": (self.dictionary_model, self.dictionary_fit),
               "feedthrough": (self.exact_model, self.exact_fit),
               "paper": (self.paper_model, self.paper_fit)}
        return {k: v for k, v in out.items() if v[0] is not None}


def _form(lifting: str, feedthrough: bool | None, method: str) -> str:
    """The form to write (``feedthrough`` overrides ``lifting``), ``method`` checked."""
    if feedthrough is not None:
        lifting = "feedthrough" if feedthrough else "paper"
    if lifting not in LIFTINGS:
        raise IdentificationError(f"lifting must be one of {', '.join(LIFTINGS)}, got "
                                  f"{lifting!r}")
    if method not in METHODS:
        raise IdentificationError(f"method must be one of {', '.join(METHODS)}, got "
                                  f"{method!r}")
    return lifting


def _plan(recs: list[Record], holdout: float | None, validation: Sequence[Record] | None,
          dt: float, folds: int) -> tuple[list[Record], list[Fold], str]:
    """Estimation records, validation folds and the scheme's name, within ``MAX_SAMPLES``."""
    total = sum(len(r) for r in recs) + sum(len(r) for r in validation or ())
    if total > MAX_SAMPLES:
        raise DataTooLongError(
            f"{total:,} samples at dt {dt:g} s, more than the {MAX_SAMPLES:,} identify takes "
            f"(an hour at 100 Hz): identify a part of the data, or a coarser --dt")
    if validation is not None:
        val = [resample(r, dt) for r in validation]
        return recs, [Fold(tuple(recs), tuple(val))], "validation records"
    if holdout is not None:
        est, val = split_holdout(recs, holdout)
        return est, [Fold(tuple(est), tuple(val))], f"last {holdout:g} of each record held out"
    fl = make_folds(recs, folds)
    return recs, fl, f"{len(fl)}-fold {fold_scheme(recs, folds)}"


def _choose_dictionary(est: list[Record], folds: list[Fold], options: dict, dt: float,
                       method: str, observer_config, grids, scheme: str
                       ) -> tuple[dict, Search | None]:
    """``identify_dictionary`` options with the dictionary chosen by validation (the grid of
    what the caller left open), and the search (None when nothing was open)."""
    if method != "edmdc" or "dictionary" in options:
        return options, None
    n_rbfs = [options["n_rbf"]] if options.get("n_rbf") is not None else list(grids[0])
    ridges = [options["ridge"]] if options.get("ridge") is not None else list(grids[1])
    if len(n_rbfs) == 1 and len(ridges) == 1:
        return {**options, "n_rbf": n_rbfs[0], "ridge": ridges[0]}, None
    extra = {k: options[k] for k in ("offset", "width", "input_products") if k in options}
    search = search_dictionary(est, folds, dt=dt, n_rbfs=n_rbfs, ridges=ridges,
                               observer_config=observer_config, inputs=INPUTS,
                               scheme=scheme, **extra)
    c = search.chosen
    # The dictionary the candidate was scored with: built from all estimation records.
    chosen = dictionary_for(est, c.n_rbf, inputs=INPUTS, **extra)
    return {**options, "n_rbf": c.n_rbf, "ridge": c.ridge, "dictionary": chosen}, search


def check_stability(models: dict, lifting: str, allow_unstable: bool) -> list[str]:
    """One line per stabilised or unstable form of ``models`` (keyed by ``LIFTINGS``).

    Raises
    ------
    UnstableModelError
        The form ``lifting`` (the one to be written) has ``rho(Al) >= 1`` and
        ``allow_unstable`` is False.
    """
    notes = []
    dm = models["dictionary"]
    if dm.source.get("stabilised"):
        notes.append(f"stabilised: the least-squares Al of the dictionary form had spectral "
                     f"radius {dm.source['rho_fit']:.3f}; its eigenvalues were projected onto "
                     f"{STABLE_RADIUS} and B refitted (dictionary_fit.project_stable)")
    for name, mdl in models.items():
        rho = spectral_radius(mdl.Al)
        if rho < 1.0:
            continue
        if name == lifting and not allow_unstable:
            raise UnstableModelError(
                f"refused: the {name} form's Al has spectral radius {rho:.3f} >= 1 (an "
                f"unstable model would drive the observer and the controller's design); "
                f"record more data or use fewer RBFs, or --allow-unstable to write it anyway")
        notes.append(f"unstable: the {name} form's Al has spectral radius {rho:.3f}"
                     + (" (written: --allow-unstable)" if name == lifting else
                        " (carried in the file; its observer form would inherit it)"))
    return notes


#: Most samples identify takes, after resampling (an hour at 100 Hz: the shipped excitation
#: is 36,000; a million samples took 48 s and 1.9 GB before and gave a diverging model).
MAX_SAMPLES = 360_000
#: Figures of the written form that must be finite (a NaN one means a diverged prediction).
_CORE_FIGURES = ("observer", "one_step", "horizon")
#: Least validation figures of a dictionary model written without ``allow_weak``: observer
#: fit [%] on held-out data (measured: 40 s of excitation with 9 RBFs and more validates at
#: Fg 68 % and below, and its closed loop estimates Fd at -18 % and below).
WEAK_FLOORS = {"observer/ground_force": 80.0, "observer/drag_force": 50.0}


def check_finite(fit: dict[str, float], form: str, allow_unstable: bool) -> list[str]:
    """Refuse (or, with ``allow_unstable``, note) a form with a non-finite validation figure
    (``_CORE_FIGURES``): its prediction diverged on held-out data.

    Raises
    ------
    UnstableModelError
        Unless ``allow_unstable``.
    """
    diverged = sorted(k for k, v in fit.items()
                      if not math.isfinite(v) and k.split("/")[0] in _CORE_FIGURES)
    if not diverged:
        return []
    what = f"{', '.join(diverged[:3])}{', ...' if len(diverged) > 3 else ''}"
    if not allow_unstable:
        raise UnstableModelError(f"refused: the {form} form's validation is not finite "
                                 f"({what}): its prediction diverged on held-out data; "
                                 f"--allow-unstable writes it anyway")
    return [f"diverged (written: --allow-unstable): the {form} form's {what} is not finite"]


def check_weak(fit: dict[str, float], allow_weak: bool, what: str) -> list[str]:
    """Refuse (or, with ``allow_weak``, note) a dictionary model whose validation is below
    ``WEAK_FLOORS`` or whose fold models disagree past ``SPREAD_LIMIT``.

    Raises
    ------
    WeakModelError
        With what failed and what to do, unless ``allow_weak``.
    """
    why = [f"{k.split('/')[1]} validates at {fit.get(k, math.nan):.1f} % (< {v:g} %)"
           for k, v in WEAK_FLOORS.items() if not fit.get(k, math.nan) >= v]
    why += [f"the fold models disagree on {o} by {fit[f'fold_spread/{o}']:.2f} of its spread "
            f"(> {SPREAD_LIMIT:g})" for o in ("ground_force", "drag_force")
            if fit.get(f"fold_spread/{o}", 0.0) > SPREAD_LIMIT]
    if not why:
        return []
    line = (f"the dictionary model ({what}) is not determined by these data: "
            + "; ".join(why))
    if not allow_weak:
        raise WeakModelError(f"refused: {line}; use fewer RBFs (the default search) or "
                             f"record more, or --allow-weak to write it anyway")
    return [f"weak (written: --allow-weak): {line}"]


def identify(
    records: Sequence[Record],
    *,
    dt: float = 0.01,
    order: int = len(OUTPUTS),
    horizon: int | None = None,
    feedthrough: bool | None = None,
    lifting: str = "dictionary",
    method: str = "edmdc",
    dictionary_options: dict | None = None,
    holdout: float | None = None,
    validation: Sequence[Record] | None = None,
    folds: int = DEFAULT_FOLDS,
    k_thrust: float = DEFAULT_K_THRUST,
    source: dict | None = None,
    observer_config=None,
    grids: tuple[Sequence[int], Sequence[float]] = (N_RBF_GRID, RIDGE_GRID),
    allow_unstable: bool = False,
    allow_weak: bool = False,
) -> Identification:
    """Resample, choose the dictionary, fit every form, validate like deployment.

    Validation (``evie_estimator.identification.validation``): by default ``folds``-fold
    cross-validation (leave-records-out with many records, contiguous blocks of every record
    otherwise); each form's figures are its observer's on the held-out parts, fed the
    measured height and velocity, pooled over the folds; the models returned are fitted on
    all records. With ``validation`` records, or a ``holdout`` fraction (the last part of
    every record), the
    models are fitted on the rest and scored on those.

    The lifted forms are identified the same way: the exact one (N4SID with D, lifted
    with feedthrough) and the paper's (N4SID with D = 0, lifted without D); the dictionary form
    by ``evie_estimator.identification.dictionary_fit.identify_dictionary`` with ``method``, its
    RBF count and ridge chosen on the folds by ``evie_estimator.identification.dictionary_search``
    unless ``dictionary_options`` fixes them (a fixed one leaves the other searched). The model
    returned is the requested form (``lifting``); its ``fit`` holds its own figures and the
    other forms' under ``<form>/...`` (e.g. ``paper/observer/drag_force``), so the
    comparison travels with the file.

    Parameters
    ----------
    records : sequence of Record
        Estimation data (several records are concatenated without crossing boundaries).
    dt : float
        Model sample time [s].
    order, horizon : int
        N4SID order (must equal the number of outputs to lift) and horizon (None: auto).
    feedthrough : bool, optional
        Former switch between the lifted forms: True is ``lifting="feedthrough"``, False
        ``lifting="paper"`` (overrides ``lifting`` when given).
    lifting : {"dictionary", "feedthrough", "paper"}
        Form of the model returned (``LIFTINGS``).
    method : {"edmdc", "n4sid"}
        Identification of the dictionary form.
    dictionary_options : dict, optional
        Keyword arguments of ``identify_dictionary`` (``n_rbf``, ``ridge``, ``offset``,
        ``q_folds``, ``horizon``, ``dictionary``); ``n_rbf`` and ``ridge`` None (or absent)
        are searched.
    holdout : float, optional
        Hold out this fraction from the end of every record instead of cross-validating.
    validation : sequence of Record, optional
        Separate validation records (e.g. another bag).
    folds : int
        Cross-validation folds.
    k_thrust : float
        k_T [N/V^2] the thrust input was computed with (recorded in ``source``).
    source : dict, optional
        Extra provenance merged into the model's ``source``.
    observer_config : ObserverConfig, optional
        The observer design validation runs (default: the node's).
    grids : (n_rbfs, ridges)
        The dictionary search's grid.
    allow_unstable : bool
        Write a requested form whose Al is unstable instead of refusing it.
    allow_weak : bool
        Write a dictionary form that fails ``check_weak`` instead of refusing it.

    Raises
    ------
    UnstableModelError
        The requested form is unstable (and ``allow_unstable`` is False).
    WeakModelError
        The requested dictionary form fails ``check_weak`` (and ``allow_weak`` is False).
    """
    lifting = _form(lifting, feedthrough, method)
    est, fold_list, scheme = _plan([resample(r, dt) for r in records], holdout, validation,
                                   dt, folds)
    options = {k: v for k, v in (dictionary_options or {}).items() if v is not None}
    options, search = _choose_dictionary(est, fold_list, options, dt, method,
                                         observer_config, grids, scheme)
    models, results, fits = _fit_forms(est, fold_list, options, dt, order, horizon, method,
                                       observer_config)
    notes = _checks(models, fits, lifting, allow_unstable, allow_weak)
    common, verdict_lines = _shared_source(est, fold_list, scheme, dt, k_thrust,
                                           models["dictionary"], fits[lifting], search)
    finals = _final_forms(models, fits, results, common, source)
    held = tuple(r for f in fold_list for r in f.test)
    return Identification(finals[lifting], finals["feedthrough"], results["feedthrough"],
                          fits["feedthrough"], finals["paper"], results["paper"], fits["paper"],
                          tuple(est), held, dict(finals[lifting].source),
                          dictionary_model=finals["dictionary"],
                          dictionary_fit=fits["dictionary"], lifting=lifting, search=search,
                          verdict=tuple(verdict_lines), notes=tuple(notes))


def _fit_lifted(data: Sequence[Record], feedthrough: bool, dt: float, order: int,
                horizon: int | None) -> tuple[N4SIDResult, LiftedModel]:
    """N4SID on ``data`` and its lifting: the exact form (with D) or the paper's (D = 0)."""
    res = n4sid([r.u for r in data], [r.y for r in data], order=order, horizon=horizon,
                feedthrough=feedthrough)
    return res, lift_identified(res, dt=dt, inputs=INPUTS, outputs=OUTPUTS,
                                feedthrough=feedthrough)


def _fit_forms(est: list[Record], fold_list: list[Fold], options: dict, dt: float, order: int,
               horizon: int | None, method: str, observer_config
               ) -> tuple[dict, dict[str, N4SIDResult], dict[str, dict[str, float]]]:
    """Every form fitted on all records and cross-validated: models, N4SID results, fits."""
    from evie_estimator.identification.dictionary_fit import identify_dictionary
    from evie_estimator.identification.error_fit import fit_error_model

    def fit_dictionary(data: Sequence[Record]) -> DictionaryModel:
        return identify_dictionary(list(data), dt=dt, method=method, inputs=INPUTS, **options)

    exact_result, exact_model = _fit_lifted(est, True, dt, order, horizon)
    paper_result, paper_model = _fit_lifted(est, False, dt, order, horizon)
    dict_model = fit_dictionary(est)
    cv = {"observer_config": observer_config}
    held: dict[str, list] = {form: [] for form in LIFTINGS}
    fits = {
        "dictionary": cross_validate(fit_dictionary, fold_list, spread=len(fold_list) > 1,
                                     held=held["dictionary"], **cv),
        "feedthrough": cross_validate(lambda d: _fit_lifted(d, True, dt, order, horizon)[1],
                                      fold_list, held=held["feedthrough"], **cv),
        "paper": cross_validate(lambda d: _fit_lifted(d, False, dt, order, horizon)[1],
                                fold_list, held=held["paper"], **cv),
    }
    # Each form's own error on the held-out parts: the bands of its estimates on the robot.
    errors = {form: fit_error_model(runs) for form, runs in held.items()}
    errors = {form: em for form, em in errors.items() if em is not None}
    lifted_errors = {f: errors[f] for f in ("feedthrough", "paper") if f in errors}
    models = {"dictionary": dict_model.with_(uncertainty={
                  f: errors[f] for f in ("dictionary",) if f in errors}),
              "feedthrough": exact_model.with_(uncertainty=lifted_errors),
              "paper": paper_model.with_(uncertainty=lifted_errors)}
    return models, {"feedthrough": exact_result, "paper": paper_result}, fits


def _shared_source(est: list[Record], fold_list: list[Fold], scheme: str, dt: float,
                   k_thrust: float, dict_model: DictionaryModel, fit: dict[str, float],
                   search: Search | None) -> tuple[dict, list[str]]:
    """The ``source`` every form shares, with the data verdict and the search; the verdict."""
    d = dict_model.dictionary
    cov = coverage(est, d.centres, dict_model.n_states * (dict_model.n_states + len(INPUTS)
                                                           + d.input_size))
    enough, verdict_lines = verdict(cov, fit)
    common = _provenance(est, fold_list, scheme, dt, k_thrust)
    common["data_verdict"] = {"enough": enough, "lines": verdict_lines}
    if search is not None:
        common["dictionary_search"] = search.to_dict()
    return common, verdict_lines


def _final_forms(models: dict, fits: dict, results: dict, common: dict,
                 source: dict | None) -> dict[str, LiftedModel | DictionaryModel]:
    """Every form with its fits and provenance (``_final_form``), keyed by ``LIFTINGS``."""
    finals = {name: _final_form(name, models, fits, results, common, source)
              for name in LIFTINGS}
    # The dictionary model carries the lifted one (feedthrough and paper forms from one file).
    finals["dictionary"] = finals["dictionary"].with_(lifted=finals["feedthrough"])
    return finals


def _checks(models: dict, fits: dict, lifting: str, allow_unstable: bool,
            allow_weak: bool) -> list[str]:
    """Every refusal rule on the form to be written; the notes of what passed with a flag."""
    notes = check_stability(models, lifting, allow_unstable)
    notes += check_finite(fits[lifting], lifting, allow_unstable)
    if lifting == "dictionary":
        dm = models["dictionary"]
        what = f"{dm.dictionary.n_rbf} RBFs, ridge {dm.source['ridge']:g}"
        notes += check_weak(fits["dictionary"], allow_weak, what)
    return notes


def _provenance(est: Sequence[Record], fold_list: Sequence[Fold], scheme: str, dt: float,
                k_thrust: float) -> dict:
    """The ``source`` entries every form shares: data, validation, operating region."""
    lo, hi = np.percentile(np.vstack([r.y for r in est])[:, 0], [2.0, 98.0])
    v_all = np.concatenate([r.voltage for r in est])
    held = [r for f in fold_list for r in f.test]
    return {
        "generator": "evie_estimator.identification.pipeline.identify",
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "dt": float(dt),
        "k_thrust": float(k_thrust),
        "input_delay": 1,
        "inputs_alignment": "u[k] in effect over [t(k-1), t(k)); thrust = k_thrust V^2",
        "records": [r.name for r in est],
        "validation_records": sorted({r.name.split(" (")[0] for r in held}),
        "validation": {"scheme": scheme, "folds": len(fold_list),
                       "observer_fed": observer_feed(held), "horizon_s": HORIZON},
        "samples": {"estimation": int(sum(len(r) for r in est)),
                    "validation": int(sum(len(r) for r in held))},
        "operating_region": {"height": [float(lo), float(hi)],
                             "voltage": [float(v_all.min()), float(v_all.max())]},
    }


def _final_form(name: str, models: dict, fits: dict, results: dict, common: dict,
                source: dict | None) -> LiftedModel | DictionaryModel:
    """The form ``name`` with every form's fit (finite ones) and its provenance."""
    fit = dict(fits[name])
    for other, f in fits.items():
        if other != name:
            fit.update({f"{other}/{k}": v for k, v in f.items()})
    fit = {k: v for k, v in fit.items() if math.isfinite(v)}
    mdl = models[name]
    if name == "dictionary":
        meta = {**common, "lifting": name, **mdl.source, **(source or {})}
        return mdl.with_(fit=fit, source=meta)
    res = results[name]
    meta = {**common, "lifting": name, "order": int(res.order),
            "horizon": int(res.horizon), "algorithm": res.algorithm,
            "weighting": res.weighting,
            "singular_values": [float(x) for x in res.singular_values[:8]],
            "cond_C": float(np.linalg.cond(res.C)), **(source or {})}
    return LiftedModel(
        dt=mdl.dt, inputs=mdl.inputs, outputs=mdl.outputs, A=mdl.A, B=mdl.B, C=mdl.C,
        D=mdl.D, Al=mdl.Al, Bl=mdl.Bl, feedthrough=mdl.feedthrough, u0=mdl.u0,
        y0=mdl.y0, Q=mdl.Q, R=mdl.R, S=mdl.S, fit=fit, source=meta,
        uncertainty=mdl.uncertainty)


#: How the report names each form.
FORM_LABELS = {"dictionary": "dictionary", "feedthrough": "exact (D)",
               "paper": "paper (D = 0)"}
#: The report's rows: (key prefix, label, outputs shown, format).
_ROWS = (("observer", "observer fit %", OUTPUTS, "{:15.1f}"),
         ("observer_rms", "observer RMS", OUTPUTS[2:], "{:15.4f}"),
         ("observer_p95", "observer p95", OUTPUTS[2:], "{:15.4f}"),
         ("fold_spread", "fold spread", OUTPUTS[2:], "{:15.3f}"),
         ("one_step", "one step fit %", OUTPUTS, "{:15.1f}"),
         ("horizon", "1 s ahead fit %", OUTPUTS, "{:15.1f}"))


def format_report(ident: Identification) -> str:
    """Human-readable report: how it was validated, every form side by side (observer fed
    the measured h, w: fit, RMS and p95 error [N]; one step; 1 s ahead), the dictionary and
    its search, stability, the data verdict, N4SID's singular values and eigenvalues."""
    m = ident.model
    src = ident.source
    val = src["validation"]
    res = ident.exact_result
    hr = src["operating_region"]["height"]
    lines = [
        f"estimation: {src['samples']['estimation']} samples in {len(ident.estimation)} "
        f"record(s); validation: {val['scheme']} ({src['samples']['validation']} samples "
        f"held out), observer fed the {val['observer_fed']}"
        + (" (from /evie/state)" if val["observer_fed"] == "measured" else
           " (no /evie/state in the data: the node will see noisier inputs)"),
        f"dt {m.dt:g} s, N4SID order {res.order}, horizon {res.horizon}, heights "
        f"{hr[0] * 1e3:.2f}..{hr[1] * 1e3:.2f} mm (2nd..98th pct), k_T "
        f"{src['k_thrust']:.4g} N/V^2; model written: {ident.lifting} form", ""]
    forms = ident.forms
    lines.append(f"{'validation':<34}" + "".join(f"{FORM_LABELS[f]:>15}" for f in forms))
    for key, label, outs, fmt in _ROWS:
        for o in outs:
            row = [fit.get(f"{key}/{o}", math.nan) for _, fit in forms.values()]
            lines.append(f"  {label:<16} {o:<15}" + "".join(
                fmt.format(v) if math.isfinite(v) else f"{'-':>15}" for v in row))
    lines.append("  (observer: the form's Kalman observer on held-out data, as the node runs "
                 "it; RMS, p95: |error| [N]; fold spread: how much the fold models disagree, "
                 "relative to the output's spread; 1 s ahead: free run from the true state)")
    dm = ident.dictionary_model
    if dm is not None:
        lines += ["", *_dictionary_lines(dm, ident.search)]
    lines += ["", *ident.notes] if ident.notes else []
    lines += ["", *ident.verdict]
    lines.append("")
    sv = ident.result.singular_values
    lines.append("N4SID singular values: " + " ".join(f"{s:.3g}" for s in sv[:8]))
    lifted = "paper" if ident.lifting == "paper" else "feedthrough"
    lm = ident.paper_model if lifted == "paper" else ident.exact_model
    eig = np.linalg.eigvals(lm.Al)
    lines.append(f"eigenvalues of Al ({FORM_LABELS[lifted]}): "
                 + ", ".join(f"{z.real:.4f}{z.imag:+.4f}j (|z| {abs(z):.4f}, tau "
                             f"{_tau(z, lm.dt)})" for z in eig))
    lines.append(f"cond(C) = {np.linalg.cond(lm.C):.3g}")
    return "\n".join(lines)


def _dictionary_lines(dm: DictionaryModel, search: Search | None) -> list[str]:
    d = dm.dictionary
    lo, hi = d.height_range
    ridge = dm.source.get("ridge", math.nan)
    lines = [f"dictionary ({dm.method}): {d.n_rbf} Gaussian RBFs in height, centres "
             f"{d.centres[0] * 1e3:.3f}..{d.centres[-1] * 1e3:.3f} mm, times "
             f"{'/'.join(d.products)}, plus {'/'.join(d.extras) or 'nothing'}; input "
             f"products {'/'.join(d.input_products) or 'none'}; ridge {ridge:g}; n = "
             f"{dm.n_states} states; identified heights {lo * 1e3:.3f}..{hi * 1e3:.3f} mm"]
    rho = spectral_radius(dm.Al)
    lines.append(f"  spectral radius of Al {rho:.4f} (tau {_tau(rho, dm.dt)})")
    if search is not None:
        c = search.chosen
        lines.append(f"dictionary search ({search.scheme}, observer fed the {search.fed}; "
                     f"score = (Fg fit + Fd fit) / 2): chosen {c.n_rbf} RBFs, ridge "
                     f"{c.ridge:g} (Fg {c.fit[0]:.1f} %, Fd {c.fit[1]:.1f} %)")
        lines += search.table()
    return lines


def _tau(z: complex, dt: float) -> str:
    mag = abs(z)
    if mag <= 0 or mag >= 1:
        return "unstable" if mag >= 1 else "0 s"
    return f"{-dt / math.log(mag):.3g} s"
