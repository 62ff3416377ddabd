"""Identification pipeline without ROS: records -> models of every form -> validation -> gates.

Three forms from the same records (``evie_estimator.identification.records``): the lifted
N4SID model with feedthrough D, the paper's D = 0 form (both ``evie_model.lifted``),
and the dictionary-lifted model (``evie_estimator.identification.dictionary_fit``, EDMDc or
N4SID on the outputs and the observables), its dictionary chosen by validation
(``dictionary_search``). Every form is validated like deployment (``validation``), the form to
be written passes the acceptance gates (``gates``), and ``report.format_report`` prints it.
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from evie_estimator.errors import DataTooLongError, IdentificationError
from evie_estimator.identification.data_verdict import coverage, verdict
from evie_estimator.identification.dictionary_fit import dictionary_for
from evie_estimator.identification.dictionary_search import (
    N_RBF_GRID,
    RIDGE_GRID,
    Search,
    search_dictionary,
)
from evie_estimator.identification.gates import check_form
from evie_estimator.identification.lift import lift_identified
from evie_estimator.identification.n4sid import N4SIDResult, n4sid
from evie_estimator.identification.records import (
    DEFAULT_K_THRUST,
    Record,
    resample,
    split_holdout,
)
from evie_estimator.identification.validation import (
    DEFAULT_FOLDS,
    HORIZON,
    Fold,
    cross_validate,
    fold_scheme,
    make_folds,
    observer_feed,
)
from evie_model.dictionary_model import METHODS, DictionaryModel
from evie_model.lifted import INPUTS, OUTPUTS, LiftedModel

__all__ = [
    "MODEL_FORMS",
    "MAX_SAMPLES",
    "Identification",
    "identify",
]

#: Model forms ``identify`` can return: the dictionary-lifted model (default), the lifted
#: N4SID model with feedthrough, the paper's D = 0 form.
MODEL_FORMS: tuple[str, ...] = ("dictionary", "feedthrough", "paper")
#: Most samples identify takes, after resampling (an hour at 100 Hz: the shipped excitation
#: is 36,000; a million samples took 48 s and 1.9 GB before and gave a diverging model).
MAX_SAMPLES = 360_000


@dataclass(frozen=True, eq=False)
class Identification:
    """What :func:`identify` produced: the model to save and what the report shows.

    ``model`` is the requested form (``form``) with its ``fit`` and ``source``;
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
    form: str = "feedthrough"
    search: Search | None = None
    verdict: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    @property
    def result(self) -> N4SIDResult:
        """The N4SID result of the lifted form behind ``model`` (the feedthrough one for the
        dictionary form)."""
        return self.paper_result if self.form == "paper" else self.exact_result

    @property
    def forms(self) -> dict[str, tuple[LiftedModel | DictionaryModel, dict]]:
        """Every identified form and its validation fit, keyed by ``MODEL_FORMS`` names."""
        out = {"dictionary": (self.dictionary_model, self.dictionary_fit),
               "feedthrough": (self.exact_model, self.exact_fit),
               "paper": (self.paper_model, self.paper_fit)}
        return {k: v for k, v in out.items() if v[0] is not None}


def _form(form: str, feedthrough: bool | None, method: str) -> str:
    """The form to write (``feedthrough`` overrides ``form``), ``method`` checked."""
    if feedthrough is not None:
        form = "feedthrough" if feedthrough else "paper"
    if form not in MODEL_FORMS:
        raise IdentificationError(f"form must be one of {', '.join(MODEL_FORMS)}, got "
                                  f"{form!r}")
    if method not in METHODS:
        raise IdentificationError(f"method must be one of {', '.join(METHODS)}, got "
                                  f"{method!r}")
    return form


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




def identify(
    records: Sequence[Record],
    *,
    dt: float = 0.01,
    order: int = len(OUTPUTS),
    horizon: int | None = None,
    feedthrough: bool | None = None,
    form: str = "dictionary",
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
    returned is the requested form (``form``); its ``fit`` holds its own figures and the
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
        Former switch between the lifted forms: True is ``form="feedthrough"``, False
        ``form="paper"`` (overrides ``form`` when given).
    form : {"dictionary", "feedthrough", "paper"}
        Form of the model returned (``MODEL_FORMS``).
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
    form = _form(form, feedthrough, method)
    est, fold_list, scheme = _plan([resample(r, dt) for r in records], holdout, validation,
                                   dt, folds)
    options = {k: v for k, v in (dictionary_options or {}).items() if v is not None}
    options, search = _choose_dictionary(est, fold_list, options, dt, method,
                                         observer_config, grids, scheme)
    models, results, fits = _fit_forms(est, fold_list, options, dt, order, horizon, method,
                                       observer_config, search)
    notes = check_form(models, fits, form, allow_unstable, allow_weak)
    common, verdict_lines = _shared_source(est, fold_list, scheme, dt, k_thrust,
                                           models["dictionary"], fits[form], search)
    finals = _final_forms(models, fits, results, common, source)
    held = tuple(r for f in fold_list for r in f.test)
    return Identification(finals[form], finals["feedthrough"], results["feedthrough"],
                          fits["feedthrough"], finals["paper"], results["paper"], fits["paper"],
                          tuple(est), held, dict(finals[form].source),
                          dictionary_model=finals["dictionary"],
                          dictionary_fit=fits["dictionary"], form=form, search=search,
                          verdict=tuple(verdict_lines), notes=tuple(notes))


def _fit_lifted(data: Sequence[Record], feedthrough: bool, dt: float, order: int,
                horizon: int | None) -> tuple[N4SIDResult, LiftedModel]:
    """N4SID on ``data``, lifted: the exact form (with D) or the paper's (D = 0)."""
    res = n4sid([r.u for r in data], [r.y for r in data], order=order, horizon=horizon,
                feedthrough=feedthrough)
    return res, lift_identified(res, dt=dt, inputs=INPUTS, outputs=OUTPUTS,
                                feedthrough=feedthrough)


def _fit_forms(est: list[Record], fold_list: list[Fold], options: dict, dt: float, order: int,
               horizon: int | None, method: str, observer_config, search: Search | None
               ) -> tuple[dict, dict[str, N4SIDResult], dict[str, dict[str, float]]]:
    """Every form fitted on all records and cross-validated: models, N4SID results, fits.

    The dictionary form's fold spread is the search's, when it chose the dictionary: the
    same fold models (to rounding), whose observers it ran over every held-out record."""
    from evie_estimator.identification.dictionary_fit import identify_dictionary
    from evie_estimator.identification.error_fit import fit_error_model

    def fit_dictionary(data: Sequence[Record]) -> DictionaryModel:
        return identify_dictionary(list(data), dt=dt, method=method, inputs=INPUTS, **options)

    exact_result, exact_model = _fit_lifted(est, True, dt, order, horizon)
    paper_result, paper_model = _fit_lifted(est, False, dt, order, horizon)
    dict_model = fit_dictionary(est)
    cv = {"observer_config": observer_config}
    held: dict[str, list] = {form: [] for form in MODEL_FORMS}
    searched = search is not None and search.chosen_spread is not None
    fits = {
        "dictionary": cross_validate(fit_dictionary, fold_list,
                                     spread=len(fold_list) > 1 and not searched,
                                     held=held["dictionary"], **cv),
        "feedthrough": cross_validate(lambda d: _fit_lifted(d, True, dt, order, horizon)[1],
                                      fold_list, held=held["feedthrough"], **cv),
        "paper": cross_validate(lambda d: _fit_lifted(d, False, dt, order, horizon)[1],
                                fold_list, held=held["paper"], **cv),
    }
    if searched and len(fold_list) > 1:
        fits["dictionary"].update({f"fold_spread/{o}": v
                                   for o, v in search.chosen_spread.items()})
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
    """Every form with its fits and provenance (``_final_form``), keyed by ``MODEL_FORMS``."""
    finals = {name: _final_form(name, models, fits, results, common, source)
              for name in MODEL_FORMS}
    # The dictionary model carries the lifted one (feedthrough and paper forms from one file).
    finals["dictionary"] = finals["dictionary"].with_(lifted=finals["feedthrough"])
    return finals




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
        meta = {**common, "form": name, **mdl.source, **(source or {})}
        return mdl.with_(fit=fit, source=meta)
    res = results[name]
    meta = {**common, "form": name, "order": int(res.order),
            "horizon": int(res.horizon), "algorithm": res.algorithm,
            "weighting": res.weighting,
            "singular_values": [float(x) for x in res.singular_values[:8]],
            "cond_C": float(np.linalg.cond(res.C)), **(source or {})}
    return LiftedModel(
        dt=mdl.dt, inputs=mdl.inputs, outputs=mdl.outputs, A=mdl.A, B=mdl.B, C=mdl.C,
        D=mdl.D, Al=mdl.Al, Bl=mdl.Bl, feedthrough=mdl.feedthrough, u0=mdl.u0,
        y0=mdl.y0, Q=mdl.Q, R=mdl.R, S=mdl.S, fit=fit, source=meta,
        uncertainty=mdl.uncertainty)
