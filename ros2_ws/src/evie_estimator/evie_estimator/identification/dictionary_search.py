"""The dictionary chosen by validation: a grid of RBF counts and ridges, scored like deployment.

The best dictionary depends on the data (a short excitation wants few RBFs, a long one
more), so ``identify`` does not guess it: every candidate ``(n_rbf, ridge)`` is fitted on
each fold's training records and scored on its held-out records by its observer fed the
measured height and velocity (``evie_estimator.identification.validation``), and the best is
chosen by

    score = (fit(Fg) + fit(Fd)) / 2        [% NRMSE, pooled over the folds],

among the candidates whose fit was stable in every fold and whose fold models agree
(``validation.fold_spread`` within ``validation.SPREAD_LIMIT``): a high score that the data
do not determine (the fold models, each fitted without a fifth of the data, estimating the
forces differently) is luck, and it does not survive a closed loop.

It is many small least squares of the same data: for one RBF count and one fold the Gram
matrix ``Zs^T Zs`` of the scaled regressors is formed once and every ridge is a solve of a
p x p system with it (``dictionary_fit.solve_scaled``); the process noise Q of each fit
follows from the same sums, ``R^T R = Ys^T Ys - W Zs^T Ys - Ys^T Zs W^T + W Zs^T Zs W^T``.
Each fit is exactly ``identify_dictionary`` on the fold's training records with the
candidate's dictionary (built once from all records: its centres, range and scales are a
design of the data's extent, not a fitted quantity), stabilised like it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from evie_estimator.errors import IdentificationError
from evie_estimator.identification.dictionary_fit import (
    STABLE_RADIUS,
    NormalEquations,
    _pairs,
    dictionary_for,
    lift_records,
    sensor_noise_basis,
)
from evie_estimator.identification.validation import (
    SPREAD_LIMIT,
    Fold,
    error_figures,
    fold_spread,
    observer_feed,
)
from evie_estimator.models.dictionary import RbfDictionary
from evie_estimator.models.dictionary_model import DictionaryModel
from evie_estimator.models.lifted import INPUTS, OUTPUTS

__all__ = ["N_RBF_GRID", "RIDGE_GRID", "SPREAD_CHECKS", "Candidate", "Search",
           "search_dictionary"]

#: RBF counts searched by default.
N_RBF_GRID: tuple[int, ...] = (4, 5, 6, 7, 8, 10, 12, 14)
#: Ridges searched by default (relative to the number of steps, scaled columns).
RIDGE_GRID: tuple[float, ...] = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1)
#: Candidates whose fold spread is checked, best score first, before the best is taken as
#: it is (each check runs every fold model over all the data).
SPREAD_CHECKS = 6
_FG, _FD = OUTPUTS.index("ground_force"), OUTPUTS.index("drag_force")


@dataclass(frozen=True)
class Candidate:
    """One point of the grid and its validation.

    Attributes
    ----------
    n_rbf, ridge : int, float
        The candidate.
    fit : (float, float)
        Pooled observer fit of Fg and Fd [%] (NaN when it failed).
    rms : (float, float)
        Pooled observer RMS error of Fg and Fd [N].
    rho_fit : float
        Largest spectral radius of the least-squares Al over the folds (before any
        stabilisation).
    error : str
        Why the candidate could not be scored ("" when it was).
    spread : (float, float) or None
        ``validation.fold_spread`` of Fg and Fd (None when not computed: only the best
        candidates are checked).
    """

    n_rbf: int
    ridge: float
    fit: tuple[float, float] = (math.nan, math.nan)
    rms: tuple[float, float] = (math.nan, math.nan)
    rho_fit: float = math.nan
    error: str = ""
    spread: tuple[float, float] | None = None

    @property
    def score(self) -> float:
        """``(fit(Fg) + fit(Fd)) / 2`` [%]; -inf when the candidate failed."""
        s = 0.5 * (self.fit[0] + self.fit[1])
        return s if math.isfinite(s) else -math.inf

    @property
    def agrees(self) -> bool:
        """True when the fold models agree (``spread`` within ``SPREAD_LIMIT``)."""
        return self.spread is not None and max(self.spread) <= SPREAD_LIMIT

    @property
    def stabilised(self) -> bool:
        """True when some fold's fit had to be stabilised."""
        return self.rho_fit >= STABLE_RADIUS


@dataclass(frozen=True)
class Search:
    """Every candidate scored, and the one chosen: among the candidates that were stable as
    fitted in every fold (all of them when none was), the best score whose fold models
    agree (``Candidate.agrees``; the best ``SPREAD_CHECKS`` are checked in order of score),
    else the best score (ties: fewer RBFs)."""

    candidates: tuple[Candidate, ...]
    chosen: Candidate
    folds: int = 0
    scheme: str = ""
    fed: str = "measured"
    extra: dict = field(default_factory=dict)

    def table(self) -> list[str]:
        """The grid as text lines, the choice marked with ``*``."""
        lines = [f"  {'n_rbf':>5} {'ridge':>8} {'Fg %':>7} {'Fd %':>7} {'Fg rms N':>9} "
                 f"{'Fd rms N':>9} {'rho(Al) fit':>11} {'spread':>7}"]
        for c in self.candidates:
            mark = "*" if c is self.chosen else " "
            if c.error:
                lines.append(f"{mark} {c.n_rbf:>5} {c.ridge:>8.0e}  failed: {c.error}")
                continue
            note = " (stabilised)" if c.stabilised else ""
            spread = f"{max(c.spread):7.3f}" if c.spread is not None else f"{'':7}"
            lines.append(f"{mark} {c.n_rbf:>5} {c.ridge:>8.0e} {c.fit[0]:7.1f} {c.fit[1]:7.1f} "
                         f"{c.rms[0]:9.4f} {c.rms[1]:9.4f} {c.rho_fit:11.4f} {spread}{note}")
        return lines

    def to_dict(self) -> dict:
        """Plain YAML values for the model file's ``source``."""
        return {"score": "(observer fit Fg + fit Fd) / 2, pooled over the folds",
                "folds": self.folds, "scheme": self.scheme, "fed": self.fed,
                "chosen": {"n_rbf": self.chosen.n_rbf, "ridge": self.chosen.ridge},
                "grid": [[c.n_rbf, c.ridge, _plain(c.fit[0]), _plain(c.fit[1]),
                          _plain(max(c.spread)) if c.spread is not None else None]
                         for c in self.candidates],
                "grid_columns": ["n_rbf", "ridge", "fit Fg %", "fit Fd %", "fold spread"]}


def _plain(x: float) -> float | None:
    return round(float(x), 2) if math.isfinite(x) else None


class _Fold:
    """One fold's training steps for one dictionary: their normal equations, operating
    point and sensor-noise basis, from which every ridge's model follows."""

    def __init__(self, d: RbfDictionary, train: Sequence[Any], inputs: tuple[str, ...]
                 ) -> None:
        it = inputs.index("thrust")
        fi = inputs.index("external_force") if "external_force" in inputs else None
        Xs, us = lift_records(train, d, inputs)
        self.x0 = np.vstack(Xs).mean(axis=0)
        self.u0 = np.vstack(us).mean(axis=0)
        self.eq = NormalEquations.of(_pairs(Xs, us, d, fi), (self.x0, self.u0))
        y_all, u_all = np.vstack([r.y for r in train]), np.vstack(us)
        self.R = sensor_noise_basis(d, y_all[:, 0], y_all[:, 1], u_all[:, it])

    def model(self, d: RbfDictionary, ridge: float, dt: float, inputs: tuple[str, ...]
              ) -> tuple[DictionaryModel, float]:
        """The fold's model for ``ridge`` (``identify_dictionary`` on the fold, with Q from
        the sums) and the spectral radius of its LS fit."""
        W, rho = self.eq.solve(ridge)
        Al, D, E = self.eq.unscaled(W)
        model = DictionaryModel(dt=dt, inputs=inputs, outputs=OUTPUTS, dictionary=d, Al=Al,
                                Bl=Al @ D, D=D, u0=self.u0, x0=self.x0, E=E, v0=self.eq.v0,
                                Q=self.eq.residual_covariance(W), R_height=self.R[0],
                                R_velocity=self.R[1])
        return model, rho


def _score(d: RbfDictionary, sums: Sequence[_Fold], folds: Sequence[Fold], ridge: float,
           dt: float, inputs: tuple[str, ...], observer_config: Any) -> Candidate:
    """The candidate's observer figures pooled over the folds."""
    from evie_estimator.observers.factory import make_observer

    truth, pred, rhos = [], [], []
    try:
        for s, fold in zip(sums, folds, strict=True):
            model, rho = s.model(d, ridge, dt, inputs)
            rhos.append(rho)
            obs = make_observer(model, observer_config)
            for rec in fold.test:
                est, _ = obs.run(rec.observed, rec.u)
                truth.append(rec.y[:, (_FG, _FD)])
                pred.append(est[:, (_FG, _FD)])
    except (ValueError, np.linalg.LinAlgError) as exc:  # the observer's design errors
        return Candidate(d.n_rbf, ridge, rho_fit=max(rhos, default=math.nan),
                         error=str(exc).splitlines()[0][:120])
    p = np.vstack(pred)
    if not np.all(np.isfinite(p)):
        return Candidate(d.n_rbf, ridge, rho_fit=max(rhos), error="non-finite estimates")
    f = error_figures(np.vstack(truth), p)
    return Candidate(d.n_rbf, ridge, (float(f["fit"][0]), float(f["fit"][1])),
                     (float(f["rms"][0]), float(f["rms"][1])), float(max(rhos)))


def search_dictionary(records: Sequence[Any], folds: Sequence[Fold], *, dt: float,
                      n_rbfs: Sequence[int] = N_RBF_GRID,
                      ridges: Sequence[float] = RIDGE_GRID, observer_config: Any = None,
                      inputs: Sequence[str] = INPUTS, scheme: str = "",
                      **dictionary_options: Any) -> Search:
    """Score every ``(n_rbf, ridge)`` on ``folds`` and choose the best (module docstring).

    Parameters
    ----------
    records : sequence of Record
        All estimation records (the dictionary of each RBF count is built from them).
    folds : sequence of Fold
        Cross-validation folds over the same records (``validation.make_folds``).
    dt : float
        Sample time [s].
    n_rbfs, ridges : sequences
        The grid.
    observer_config : ObserverConfig, optional
        The observer design the candidates are scored with (the node's defaults).
    dictionary_options
        ``offset``, ``width``, ``input_products`` of ``dictionary_fit.dictionary_for``.

    Raises
    ------
    IdentificationError
        No candidate could be scored (each one's reason is in the message).
    """
    from evie_estimator.observers.gains import ObserverConfig

    inputs = tuple(inputs)
    cfg = observer_config or ObserverConfig()
    out = []
    dictionaries, sums = {}, {}
    for q in n_rbfs:
        d = dictionaries[int(q)] = dictionary_for(records, int(q), inputs=inputs,
                                                  **dictionary_options)
        sums[int(q)] = [_Fold(d, fold.train, inputs) for fold in folds]
        out.extend(_score(d, sums[int(q)], folds, float(r), dt, inputs, cfg) for r in ridges)
    scored = [c for c in out if not c.error]
    if not scored:
        raise IdentificationError("no dictionary candidate could be validated: "
                                  + "; ".join(f"{c.n_rbf} RBFs, ridge {c.ridge:g}: {c.error}"
                                              for c in out[:3]))
    # A fit that had to be stabilised in some fold generalises worse than its score says
    # (measured: 40 s of excitation, 16 RBFs, ridge 1e-6 stabilised scored Fd 63.6 % and gave
    # a closed loop of 1.5 %; ridge 1e-2, stable as fitted, 70.8 % and 60.6 %): such a
    # candidate is chosen only when none is stable as fitted. Among those, the fold models
    # must agree (validation.SPREAD_LIMIT): a score the data do not determine is luck.
    stable = [c for c in scored if not c.stabilised] or scored
    ranked = sorted(stable, key=lambda c: (-round(c.score, 6), c.n_rbf, -c.ridge))
    checked = _check_spread(ranked, folds, dictionaries, sums, dt, inputs, cfg)
    chosen = [checked[id(c)] for c in ranked if id(c) in checked]
    best = next((c for c in chosen if c.agrees), chosen[0])
    return Search(tuple(checked.get(id(c), c) for c in out), best, len(folds), scheme,
                  observer_feed([r for f in folds for r in f.test]))


def _check_spread(ranked: Sequence[Candidate], folds: Sequence[Fold], dictionaries: dict,
                  sums: dict, dt: float, inputs: tuple[str, ...], cfg: Any
                  ) -> dict[int, Candidate]:
    """The ``SPREAD_CHECKS`` best candidates with their fold spread, in order of score, up to
    the first whose fold models agree; keyed by ``id`` of the candidate checked."""
    checked = {}
    held = [r for fold in folds for r in fold.test if len(r) >= 3]
    for c in ranked[:SPREAD_CHECKS]:
        models = [s.model(dictionaries[c.n_rbf], c.ridge, dt, inputs)[0]
                  for s in sums[c.n_rbf]]
        spread = fold_spread(models, held, cfg)
        checked[id(c)] = replace(c, spread=(float(spread[_FG]), float(spread[_FD])))
        if checked[id(c)].agrees:
            break
    return checked
