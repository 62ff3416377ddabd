"""Identification pipeline without ROS: bag -> aligned arrays -> models of every form -> fit.

Three forms from the same records: the lifted N4SID model with feedthrough D, the paper's
D = 0 form (both ``evie_estimator.lifted``), and the dictionary-lifted model
(``evie_estimator.dictionary_fit``, EDMDc or N4SID on the outputs and the observables).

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

from .dictionary_model import METHODS, DictionaryModel
from .errors import DataShapeError, DataTooShortError, IdentificationError
from .lifted import INPUTS, OUTPUTS, LiftedModel, lift_identified
from .n4sid import N4SIDResult, n4sid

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
    "format_report",
]

TRUTH_TOPIC = "/evie/truth"
PUMP_TOPIC = "/evie/pump_cmd"
#: Pump thrust coefficient k_T [N/V^2] of the simulator's default plant (DESIGN.md).
DEFAULT_K_THRUST = 2.43e-3
_GAP_FACTOR = 1.5  # a stamp step above this many sample periods splits a record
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
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    name: str
    voltage: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def dt(self) -> float:
        """Median sample period [s]."""
        return float(np.median(np.diff(self.t))) if len(self) > 1 else math.nan

    def part(self, start: int, stop: int | None, suffix: str) -> Record:
        """Samples ``start:stop`` as a new record named ``name + suffix``."""
        sl = slice(start, stop)
        return Record(self.t[sl], self.u[sl], self.y[sl], self.name + suffix, self.voltage[sl])


def records_from_arrays(
    t: np.ndarray,
    voltage: np.ndarray,
    external_force: np.ndarray,
    y: np.ndarray,
    *,
    k_thrust: float = DEFAULT_K_THRUST,
    name: str = "arrays",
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
    """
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
    known = np.isfinite(voltage)
    first = int(np.argmax(known)) if known.any() else n
    t, voltage, fe, y = t[first:], voltage[first:], fe[first:], y[first:]
    n = t.shape[0]
    if n < 3:
        raise DataTooShortError(f"{name}: {n} samples with a known voltage; record longer runs")
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0))
        raise DataShapeError(f"{name}: sample times do not increase at sample {k + 1} "
                             f"({t[k]:.6f} s then {t[k + 1]:.6f} s)")
    period = float(np.median(steps))
    cuts = np.flatnonzero(steps > _GAP_FACTOR * period) + 1
    bounds = [0, *cuts.tolist(), n]
    u = np.column_stack([k_thrust * voltage**2, fe])
    out = []
    for s, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        if b - a < 3:
            continue
        label = name if len(bounds) == 2 else f"{name}[{s}]"
        out.append(Record(t[a:b], u[a:b], y[a:b], label, voltage[a:b]))
    return out


def read_bag(
    path: str | Path,
    *,
    k_thrust: float = DEFAULT_K_THRUST,
    voltage_source: str = "command",
    accept_damaged: bool = False,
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

    Raises
    ------
    evie_bag.BagError
        Missing or unreadable bag, missing topic; a damaged bag without ``accept_damaged``
        (the message says what was recovered).
    DataTooShortError
        No truth sample has a command before it.
    """
    from evie_bag import read_arrays

    from .timebase import inputs_into_samples

    if voltage_source not in ("command", "applied"):
        raise IdentificationError(
            f"voltage_source must be 'command' or 'applied', got {voltage_source!r}"
        )
    topics = [TRUTH_TOPIC] + ([PUMP_TOPIC] if voltage_source == "command" else [])
    arrays = read_arrays(path, topics=topics)
    if not arrays.complete and not accept_damaged:
        from evie_bag import BagDamagedError

        raise BagDamagedError(f"{arrays.report.line()}; --accept-damaged identifies from "
                              f"what it holds")
    truth = arrays[TRUTH_TOPIC]
    y = np.column_stack([truth[name] for name in OUTPUTS])
    if voltage_source == "command":
        cmd = arrays[PUMP_TOPIC]
        volts = inputs_into_samples(truth.stamp_ns, cmd.stamp_ns, cmd["voltage"], "command")
        if not np.any(np.isfinite(volts)):
            raise DataTooShortError(
                f"{path}: no {TRUTH_TOPIC} sample has a {PUMP_TOPIC} command before it"
            )
    else:
        volts = truth["pump_voltage"]
    return records_from_arrays(truth.time("stamp"), volts, truth["external_force"], y,
                               k_thrust=k_thrust, name=Path(path).name)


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
        return Record(record.t[:stop:r], u, y[: n + 1], record.name, v)
    grid = np.arange(record.t[0], record.t[-1] + 1e-12, dt)
    y = np.column_stack([np.interp(grid, record.t, record.y[:, k]) for k in range(4)])
    idx = np.clip(np.searchsorted(record.t, grid, side="right") - 1, 0, len(record) - 1)
    return Record(grid, record.u[idx], y, record.name, record.voltage[idx])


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


def _pooled_fit(truth: list[np.ndarray], pred: list[np.ndarray]) -> np.ndarray:
    """NRMSE fit per channel over several records pooled (each record's own prediction)."""
    y = np.vstack(truth)
    e = np.vstack([a - b for a, b in zip(truth, pred, strict=True)])
    den = np.linalg.norm(y - y.mean(axis=0), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, 100.0 * (1.0 - np.linalg.norm(e, axis=0) / den), np.nan)


def evaluate(model: LiftedModel | DictionaryModel, records: Sequence[Record],
             observer_config=None) -> dict:
    """Fit figures [% NRMSE] of a lifted or dictionary model on validation records.

    Keys ``one_step/<output>`` (``X[k+1]`` predicted from the true ``X[k]``, ``u[k]``,
    ``u[k+1]``; for the dictionary model X is lifted from the true outputs), ``sim/<output>``
    (free run from the true ``X[0]``) and ``observer/<output>`` (the model's steady-state
    Kalman observer, ``evie_estimator.observers.make_observer``, fed the true height and
    velocity only).
    """
    from .observer_design import ObserverConfig
    from .observers import make_observer

    obs = make_observer(model, observer_config or ObserverConfig())
    lifted = isinstance(model, DictionaryModel)
    n_out = len(OUTPUTS)
    t1, p1, ts, ps, to, po = [], [], [], [], [], []
    for rec in records:
        if len(rec) < 3:
            continue
        X = model.lift(rec.y, rec.u) if lifted else rec.y
        t1.append(rec.y[1:])
        p1.append(model.step(X[:-1], rec.u[:-1], rec.u[1:])[:, :n_out])
        ts.append(rec.y)
        ps.append(model.simulate(rec.u, X[0])[:, :n_out])
        X, _ = obs.run(rec.y[:, :2], rec.u)
        to.append(rec.y)
        po.append(X)
    if not t1:
        raise DataTooShortError("no validation record has 3 samples or more")
    fit = {}
    for kind, (truth, pred) in {"one_step": (t1, p1), "sim": (ts, ps),
                                "observer": (to, po)}.items():
        for name, f in zip(OUTPUTS, _pooled_fit(truth, pred), strict=True):
            fit[f"{kind}/{name}"] = float(f)
    return fit


@dataclass(frozen=True, eq=False)
class Identification:
    """What :func:`identify` produced: the model to save and what the report shows.

    ``model`` is the requested form (``lifting``) with its ``fit`` and ``source``;
    ``exact_*``, ``paper_*`` and ``dictionary_*`` are the three forms, all identified.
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
    holdout: float = 0.25,
    validation: Sequence[Record] | None = None,
    k_thrust: float = DEFAULT_K_THRUST,
    source: dict | None = None,
    observer_config=None,
) -> Identification:
    """Resample, hold out, fit every form, evaluate, and build the model to save.

    The lifted forms are identified the same way: the exact one (N4SID with D, lifted with
    feedthrough) and the paper's (N4SID with D = 0, lifted without D); the dictionary form
    by ``evie_estimator.dictionary_fit.identify_dictionary`` with ``method``. The model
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
        Keyword arguments of ``identify_dictionary`` (``n_rbf``, ``offset``, ``ridge``,
        ``q_folds``, ``horizon``, ``dictionary``).
    holdout : float
        Fraction held out from the end of every record when ``validation`` is None.
    validation : sequence of Record, optional
        Separate validation records (e.g. another bag).
    k_thrust : float
        k_T [N/V^2] the thrust input was computed with (recorded in ``source``).
    source : dict, optional
        Extra provenance merged into the model's ``source``.
    """
    from .dictionary_fit import identify_dictionary

    if feedthrough is not None:
        lifting = "feedthrough" if feedthrough else "paper"
    if lifting not in LIFTINGS:
        raise IdentificationError(f"lifting must be one of {', '.join(LIFTINGS)}, got "
                                  f"{lifting!r}")
    if method not in METHODS:
        raise IdentificationError(f"method must be one of {', '.join(METHODS)}, got "
                                  f"{method!r}")
    recs = [resample(r, dt) for r in records]
    if validation is None:
        est, val = split_holdout(recs, holdout)
    else:
        est, val = recs, [resample(r, dt) for r in validation]
    us, ys = [r.u for r in est], [r.y for r in est]
    lo, hi = np.percentile(np.vstack(ys)[:, 0], [2.0, 98.0])
    v_all = np.concatenate([r.voltage for r in est])

    def fit_form(ft: bool) -> tuple[N4SIDResult, LiftedModel, dict]:
        res = n4sid(us, ys, order=order, horizon=horizon, feedthrough=ft)
        mdl = lift_identified(res, dt=dt, inputs=INPUTS, outputs=OUTPUTS, feedthrough=ft)
        return res, mdl, evaluate(mdl, val, observer_config)

    exact_result, exact_model, exact_fit = fit_form(True)
    paper_result, paper_model, paper_fit = fit_form(False)
    dict_model = identify_dictionary(est, dt=dt, method=method, inputs=INPUTS,
                                     **(dictionary_options or {}))
    dict_fit = evaluate(dict_model, val, observer_config)
    fits = {"dictionary": dict_fit, "feedthrough": exact_fit, "paper": paper_fit}
    models = {"dictionary": dict_model, "feedthrough": exact_model, "paper": paper_model}
    results = {"feedthrough": exact_result, "paper": paper_result}
    common = {
        "generator": "evie_estimator.identification.identify",
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "dt": float(dt),
        "k_thrust": float(k_thrust),
        "input_delay": 1,
        "inputs_alignment": "u[k] in effect over [t(k-1), t(k)); thrust = k_thrust V^2",
        "records": [r.name for r in est],
        "validation_records": [r.name for r in val],
        "samples": {"estimation": int(sum(len(r) for r in est)),
                    "validation": int(sum(len(r) for r in val))},
        "operating_region": {"height": [float(lo), float(hi)],
                             "voltage": [float(v_all.min()), float(v_all.max())]},
    }

    def final(name: str) -> LiftedModel | DictionaryModel:
        """The form ``name`` with every form's fit and its provenance."""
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
            y0=mdl.y0, Q=mdl.Q, R=mdl.R, S=mdl.S, fit=fit, source=meta)

    finals = {name: final(name) for name in LIFTINGS}
    # The dictionary model carries the lifted one (feedthrough and paper forms from one file).
    finals["dictionary"] = finals["dictionary"].with_(lifted=finals["feedthrough"])
    return Identification(finals[lifting], finals["feedthrough"], exact_result, exact_fit,
                          finals["paper"], paper_result, paper_fit, tuple(est), tuple(val),
                          dict(finals[lifting].source),
                          dictionary_model=finals["dictionary"], dictionary_fit=dict_fit,
                          lifting=lifting)


#: How the report names each form.
FORM_LABELS = {"dictionary": "dictionary", "feedthrough": "exact (D)",
               "paper": "paper (D = 0)"}


def format_report(ident: Identification) -> str:
    """Human-readable fit report: every form side by side (one-step, free run, observer),
    the dictionary, singular values, eigenvalues, cond(C)."""
    m = ident.model
    lines = []
    src = ident.source
    held = ", ".join(src["validation_records"])
    lines.append(f"estimation: {src['samples']['estimation']} samples in "
                 f"{len(ident.estimation)} record(s); validation: "
                 f"{src['samples']['validation']} samples ({held})")
    hr = src["operating_region"]["height"]
    res = ident.exact_result
    lines.append(f"dt {m.dt:g} s, N4SID order {res.order}, horizon {res.horizon}, "
                 f"heights {hr[0] * 1e3:.2f}..{hr[1] * 1e3:.2f} mm (2nd..98th pct), "
                 f"k_T {src['k_thrust']:.4g} N/V^2; model written: {ident.lifting} form")
    lines.append("")
    forms = ident.forms
    lines.append(f"{'fit % NRMSE, validation':<32}"
                 + "".join(f"{FORM_LABELS[f]:>15}" for f in forms))
    for kind in ("one_step", "sim", "observer"):
        for o in OUTPUTS:
            row = [fit.get(f"{kind}/{o}", math.nan) for _, fit in forms.values()]
            lines.append(f"  {kind:<10} {o:<19}" + "".join(f"{v:15.1f}" for v in row))
    lines.append("  (observer: the form's Kalman observer fed the true height and velocity "
                 "only; sim: free run from the first sample)")
    dm = ident.dictionary_model
    if dm is not None:
        d = dm.dictionary
        lo, hi = d.height_range
        lines.append("")
        lines.append(f"dictionary ({dm.method}): {d.n_rbf} Gaussian RBFs in height, centres "
                     f"{d.centres[0] * 1e3:.3f}..{d.centres[-1] * 1e3:.3f} mm, times "
                     f"{'/'.join(d.products)}, plus {'/'.join(d.extras) or 'nothing'}; input "
                     f"products {'/'.join(d.input_products) or 'none'}; n = {dm.n_states} "
                     f"states; identified heights {lo * 1e3:.3f}..{hi * 1e3:.3f} mm")
        rho = float(np.max(np.abs(np.linalg.eigvals(dm.Al))))
        lines.append(f"  spectral radius of Al {rho:.4f} (tau {_tau(rho, dm.dt)})")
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


def _tau(z: complex, dt: float) -> str:
    mag = abs(z)
    if mag <= 0 or mag >= 1:
        return "unstable" if mag >= 1 else "0 s"
    return f"{-dt / math.log(mag):.3g} s"
