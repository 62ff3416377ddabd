"""Validation like deployment: folds that span every record, and a model scored as its node runs.

A model is judged by what the observer node will do with it: its observer is fed the
sensors' height and velocity (``Record.observed``: the bag's /evie/state with the sensor's
noise, or the true h, w where a record has no measurements) and the inputs as the node sees
them, and its ground and drag force estimates are compared with the truth. Beside the fit
[% NRMSE], the error in newtons (RMS and 95th percentile of |e|), so that a record whose
held-out part has little variance is not judged by a ratio alone.

Folds (``make_folds``): with at least ``k`` records, whole records are held out
(leave-records-out, records grouped into ``k`` folds of about equal length); with fewer,
every record is cut into ``k`` contiguous blocks and fold i holds out block i of each
record, so every fold spans every record. Each held-out part is predicted by the model
fitted on the rest, and the figures are pooled over all folds: every sample is predicted
once, by a model that never saw it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from evie_estimator.errors import DataTooShortError, IdentificationError
from evie_model.lifted import OUTPUTS

__all__ = [
    "DEFAULT_FOLDS",
    "HORIZON",
    "Fold",
    "make_folds",
    "fold_scheme",
    "evaluate",
    "cross_validate",
    "pooled_figures",
    "error_figures",
    "observer_feed",
    "fold_spread",
    "observer_spread",
    "SPREAD_LIMIT",
]

#: Folds of the cross-validation (fewer when the data have too few samples).
DEFAULT_FOLDS = 5
#: [s] horizon of the multi-step prediction figures (``horizon/<output>``).
HORIZON = 1.0
#: Largest ``fold_spread`` of the drag and ground force estimates of a dictionary model that
#: identify writes or chooses (without ``allow_weak``). Measured on 40 s of excitation
#: (benchmarks/bench_identify.py, case A): 4 to 6 RBFs spread 0.06 to 0.08 and kept Fd at
#: 52 to 62 % in closed loop; 7 and 8 RBFs spread 0.12 and fell to 44 and 22 %; every model
#: from 90 s or more, and the ten 6 s experiments, spread 0.03 to 0.05.
SPREAD_LIMIT = 0.10
_HORIZON_STRIDE = 10  # a multi-step prediction starts at every 10th sample
_MIN_PART = 20        # samples; a shorter held-out or training part is not used


@dataclass(frozen=True)
class Fold:
    """One split: fit on ``train``, score on ``test`` (lists of ``Record``). ``spans``:
    where each training part lies in the records ``make_folds`` was given, ``(record
    index, start, stop)`` (empty for folds made otherwise), so that sums over the training
    data of every fold can share one pass over the records."""

    train: tuple
    test: tuple
    spans: tuple[tuple[int, int, int], ...] = ()


def fold_scheme(records: Sequence[Any], k: int = DEFAULT_FOLDS) -> str:
    """``leave-records-out`` when there are at least ``k`` records, else ``blocked``."""
    return "leave-records-out" if len(records) >= k else "blocked"


def make_folds(records: Sequence[Any], k: int = DEFAULT_FOLDS) -> list[Fold]:
    """Cross-validation folds over ``records`` (module docstring).

    Raises
    ------
    DataTooShortError
        Fewer than two folds can be made (the records are too short).
    """
    if k < 2:
        raise IdentificationError(f"cross-validation needs 2 folds or more, got {k}")
    index = [i for i, r in enumerate(records) if len(r) >= 2]
    recs = [records[i] for i in index]
    if fold_scheme(recs, k) == "leave-records-out":
        groups: list[list[int]] = [[] for _ in range(k)]
        sizes = [0] * k
        for i in sorted(range(len(recs)), key=lambda j: -len(recs[j])):
            g = sizes.index(min(sizes))
            groups[g].append(i)
            sizes[g] += len(recs[i])
        return [Fold(tuple(recs[i] for i in range(len(recs)) if i not in g),
                     tuple(recs[i] for i in sorted(g)),
                     tuple((index[i], 0, len(recs[i])) for i in range(len(recs))
                           if i not in g)) for g in groups]
    folds = []
    for b in range(k):
        train, test, spans = [], [], []
        for i, r in zip(index, recs, strict=True):
            edges = np.linspace(0, len(r), k + 1).astype(int)
            a, e = int(edges[b]), int(edges[b + 1])
            if e - a >= _MIN_PART:
                test.append(r.part(a, e, f" (block {b + 1}/{k})"))
            for lo, hi in ((0, a), (e, len(r))):
                if hi - lo >= _MIN_PART:
                    train.append(r.part(lo, hi, ""))
                    spans.append((i, lo, hi))
        if train and test:
            folds.append(Fold(tuple(train), tuple(test), tuple(spans)))
    if len(folds) < 2:
        raise DataTooShortError(
            f"{sum(len(r) for r in recs)} samples cannot make 2 validation folds of "
            f"{_MIN_PART} samples or more: record longer runs")
    return folds


def error_figures(truth: np.ndarray, pred: np.ndarray) -> dict[str, np.ndarray]:
    """Per-column fit [%], RMS and 95th-percentile absolute error (units of the data)."""
    e = truth - pred
    den = np.linalg.norm(truth - truth.mean(axis=0), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        fit = np.where(den > 0, 100.0 * (1.0 - np.linalg.norm(e, axis=0) / den), np.nan)
    return {"fit": fit, "rms": np.sqrt(np.mean(e * e, axis=0)),
            "p95": np.percentile(np.abs(e), 95.0, axis=0)}


def observer_feed(records: Sequence[Any]) -> str:
    """What validation fed the observers of ``records``: ``measured`` when every record has
    the sensors' readings, else ``true h, w``."""
    return "measured" if all(r.measured is not None for r in records) else "true h, w"


def pooled_figures(parts: dict[str, tuple[list[np.ndarray], list[np.ndarray]]]
                   ) -> dict[str, float]:
    """Fit figures of pooled predictions, keyed like the model file's ``fit``.

    ``parts`` maps a kind (``observer``, ``one_step``, ``horizon``) to lists of truth and
    prediction arrays (N_i, 4). Keys: ``<kind>/<output>`` [% NRMSE], and for the observer
    also ``observer_rms/<output>`` and ``observer_p95/<output>`` [SI units].
    """
    out: dict[str, float] = {}
    for kind, (truth, pred) in parts.items():
        if not truth:
            continue
        f = error_figures(np.vstack(truth), np.vstack(pred))
        for j, name in enumerate(OUTPUTS):
            out[f"{kind}/{name}"] = float(f["fit"][j])
            if kind == "observer":
                out[f"observer_rms/{name}"] = float(f["rms"][j])
                out[f"observer_p95/{name}"] = float(f["p95"][j])
    return out


def _horizon_prediction(model: Any, X: np.ndarray, u: np.ndarray, steps: int
                        ) -> tuple[np.ndarray, np.ndarray] | None:
    """Free runs of ``steps`` samples from every ``_HORIZON_STRIDE``-th true state: the
    predicted and the true outputs at the end of each (None when the record is too short)."""
    starts = np.arange(0, len(X) - steps, _HORIZON_STRIDE)
    if not starts.size:
        return None
    S = X[starts]
    for j in range(steps):
        S = model.step(S, u[starts + j], u[starts + j + 1])
    return X[starts + steps, :len(OUTPUTS)], S[:, :len(OUTPUTS)]


def _parts(model: Any, records: Sequence[Any], observer_config: Any, horizon: float,
           held: list | None = None) -> dict[str, tuple[list[np.ndarray], list[np.ndarray]]]:
    """Truth and predictions of every kind over ``records`` (``evaluate``); each record's
    observer run also goes to ``held`` (``error_fit.HeldOutRun``) when it is a list."""
    from evie_estimator.observers.factory import make_observer
    from evie_estimator.observers.gains import ObserverConfig
    from evie_model.dictionary_model import DictionaryModel

    obs = make_observer(model, observer_config or ObserverConfig())
    lifted = isinstance(model, DictionaryModel)
    steps = max(1, int(round(horizon / model.dt)))
    n_out = len(OUTPUTS)
    parts: dict[str, tuple[list, list]] = {k: ([], []) for k in ("observer", "one_step",
                                                                 "horizon")}
    for rec in records:
        if len(rec) < 3:
            continue
        X = model.lift(rec.y, rec.u) if lifted else rec.y
        parts["one_step"][0].append(rec.y[1:])
        parts["one_step"][1].append(model.step(X[:-1], rec.u[:-1], rec.u[1:])[:, :n_out])
        est, nu = obs.run(rec.observed, rec.u)
        parts["observer"][0].append(rec.y)
        parts["observer"][1].append(est)
        if held is not None:
            held.append(_held_out(obs, model, rec, est, nu))
        hp = _horizon_prediction(model, X, rec.u, steps)
        if hp is not None:
            parts["horizon"][0].append(hp[0])
            parts["horizon"][1].append(hp[1])
    if not parts["observer"][0]:
        raise DataTooShortError("no validation record has 3 samples or more")
    return parts


def _held_out(obs: Any, model: Any, rec: Any, est: np.ndarray, nu: np.ndarray) -> Any:
    """One record's observer run for the error model (``error_fit.HeldOutRun``)."""
    from evie_estimator.identification.error_fit import HeldOutRun

    names = tuple(obs.inputs)
    push = (rec.u[:, names.index("external_force")] if "external_force" in names
            else np.zeros(len(rec)))
    region = getattr(getattr(model, "dictionary", None), "height_range", None)
    h = rec.observed[:, 0]
    oor = (h < region[0]) | (h > region[1]) if region is not None else None
    return HeldOutRun(y=rec.y, estimate=est, innovation=nu, push=push,
                      variance=np.asarray(obs.variance(0)),
                      innovation_variance=np.asarray(obs.innovation_variance),
                      dt=float(model.dt), out_of_region=oor)


def evaluate(model: Any, records: Sequence[Any], observer_config: Any = None, *,
             horizon: float = HORIZON) -> dict[str, float]:
    """Fit figures of a lifted or dictionary model on validation records.

    Keys (``pooled_figures``): ``observer/<output>`` (the model's steady-state Kalman
    observer, ``evie_estimator.observers.factory.make_observer``, fed each record's ``observed``
    height and velocity, as the node is) with ``observer_rms`` and ``observer_p95`` [SI];
    ``one_step/<output>`` (``X[k+1]`` from the true ``X[k]``, ``u[k]``, ``u[k+1]``; for the
    dictionary model X is lifted from the true outputs); ``horizon/<output>`` (the free run
    over ``horizon`` seconds from the true state at every 10th sample, scored at its end).
    """
    return pooled_figures(_parts(model, records, observer_config, horizon))


def cross_validate(fit: Callable[[Sequence[Any]], Any], folds: Sequence[Fold],
                   observer_config: Any = None, *, horizon: float = HORIZON,
                   spread: bool = False, held: list | None = None) -> dict[str, float]:
    """Figures of ``evaluate`` pooled over folds: each fold's test records predicted by
    ``fit(fold.train)``; a prediction that diverged gives a NaN figure, kept so that the
    caller can refuse the model.

    With ``spread``, also ``fold_spread/<output>``: how much the fold models disagree,
    each one's observer run over every held-out record of every fold,

        spread = sqrt(mean_k var_j(X^_j[k])) / std(y)        [-],

    the RMS over the samples of the standard deviation across the fold models, relative
    to the output's own spread. A model the data determine changes little when a fifth of
    them is left out (the shipped excitation: 0.03 for Fd); a large spread says the fit is
    decided by a few samples, and then it extrapolates by chance.

    With ``held`` (a list), every held-out record's observer run is appended to it
    (``error_fit.HeldOutRun``): what the model's error model is fitted on.
    """
    from evie_estimator.observers.gains import ObserverConfig

    pooled: dict[str, tuple[list, list]] = {}
    models = []
    for fold in folds:
        model = fit(fold.train)
        models.append(model)
        parts = _parts(model, fold.test, observer_config, horizon, held)
        for kind, (truth, pred) in parts.items():
            pooled.setdefault(kind, ([], []))
            pooled[kind][0].extend(truth)
            pooled[kind][1].extend(pred)
    figures = pooled_figures(pooled)
    if spread and len(models) > 1:
        records = [r for fold in folds for r in fold.test if len(r) >= 3]
        rel = fold_spread(models, records, observer_config or ObserverConfig())
        figures.update({f"fold_spread/{o}": float(v) for o, v in zip(OUTPUTS, rel,
                                                                      strict=True)})
    return figures


def fold_spread(models: Sequence[Any], records: Sequence[Any], observer_config: Any
                ) -> np.ndarray:
    """``sqrt(mean_k var_j(X^_j[k])) / std(y)`` per output (``cross_validate``): how much
    the observers of ``models`` disagree over ``records`` (each fed ``observed``)."""
    from evie_estimator.observers.factory import make_observer

    return observer_spread([make_observer(m, observer_config) for m in models], records)


def observer_spread(observers: Sequence[Any], records: Sequence[Any]) -> np.ndarray:
    """``fold_spread`` of observers already designed (each ``run`` over ``records``)."""
    runs = [np.vstack([o.run(r.observed, r.u)[0] for r in records]) for o in observers]
    sd = np.vstack([r.y for r in records]).std(axis=0)
    dev = np.sqrt(np.mean(np.stack(runs).var(axis=0), axis=0))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(sd > 0, dev / sd, np.nan)
