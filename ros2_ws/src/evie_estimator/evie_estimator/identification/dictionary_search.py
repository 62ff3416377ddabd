"""The dictionary chosen by validation: RBF counts and ridges, scored like deployment.

The best dictionary depends on the data (a short excitation wants few RBFs, a long one
more), so ``identify`` does not guess it: a candidate ``(n_rbf, ridge)`` of the grid is
fitted on each fold's training records and scored on its held-out records by its observer
fed the measured height and velocity (``evie_estimator.identification.validation``), and the
best is chosen by

    score = (fit(Fg) + fit(Fd)) / 2        [% NRMSE, pooled over the folds],

among the candidates whose fit was stable in every fold and whose fold models agree
(``validation.fold_spread`` within ``validation.SPREAD_LIMIT``): a high score that the data
do not determine (the fold models, each fitted without a fifth of the data, estimating the
forces differently) is luck, and it does not survive a closed loop.

Each candidate costs an observer design (a Riccati equation) and an observer run per fold.
On short data (``WHOLE_GRID_SECONDS``) every candidate is scored: the runs are short and the
score is rugged. On long data the runs are long and the score smooth over the grid
(neighbouring RBF counts and ridges score alike), so the search scores a coarse grid
(``coarse_cells``: every second RBF count from the fewest, every second ridge from the
largest) and then climbs: the unscored neighbours of the best cell, until the best has none
(the shipped 360 s excitation: 16 of the 48 candidates, the whole grid's choice). A
candidate whose fit had to be stabilised in some fold is solved but not scored while stable
ones exist: it generalises worse than its score says.

The fits are many small least squares of the same data: for one RBF count and one fold the
Gram matrix ``Zs^T Zs`` of the scaled regressors is formed once and every ridge is a solve of
a p x p system with it (``dictionary_fit.solve_scaled``); the process noise Q of each fit
follows from the same sums, ``R^T R = Ys^T Ys - W Zs^T Ys - Ys^T Zs W^T + W Zs^T Zs W^T``.
Each fit is ``identify_dictionary`` on the fold's training records with the candidate's
dictionary (to rounding; built once from all records: its centres, range and scales are a
design of the data's extent, not a fitted quantity), stabilised like it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from evie_estimator.errors import IdentificationError
from evie_estimator.identification.dictionary_fit import STABLE_RADIUS, dictionary_for
from evie_estimator.identification.fold_sums import FoldSums, fold_sums
from evie_estimator.identification.validation import (
    SPREAD_LIMIT,
    Fold,
    error_figures,
    observer_feed,
    observer_spread,
)
from evie_model.dictionary import RbfDictionary
from evie_model.dictionary_model import DictionaryModel
from evie_model.lifted import INPUTS, OUTPUTS

__all__ = ["N_RBF_GRID", "RIDGE_GRID", "SPREAD_CHECKS", "WHOLE_GRID_SECONDS", "Candidate",
           "Search", "coarse_cells", "search_dictionary"]

#: RBF counts searched by default.
N_RBF_GRID: tuple[int, ...] = (4, 5, 6, 7, 8, 10, 12, 14)
#: Ridges searched by default (relative to the number of steps, scaled columns).
RIDGE_GRID: tuple[float, ...] = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1)
#: [s] held-out data up to which every candidate of the grid is scored; more climbs from a
#: coarse grid. Short data make short observer runs (each candidate costs mostly its five
#: observer designs) and a rugged score (the 30 s rig example: the best candidate, 5 RBFs
#: and ridge 1e-3, sits between coarse cells three points below it); long data make a
#: smooth score and long runs (the 360 s excitation: 16 candidates, the whole grid's choice).
WHOLE_GRID_SECONDS = 120.0
#: Scored candidates whose fold spread is checked, best score first, before the best is
#: taken as it is (each check runs every fold observer over all the held-out data).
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
    skipped : str
        Why the candidate was solved but not scored ("" when it was scored).
    """

    n_rbf: int
    ridge: float
    fit: tuple[float, float] = (math.nan, math.nan)
    rms: tuple[float, float] = (math.nan, math.nan)
    rho_fit: float = math.nan
    error: str = ""
    spread: tuple[float, float] | None = None
    skipped: str = ""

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
    """Every candidate looked at, and the one chosen: among the candidates scored (those
    stable as fitted in every fold; all of them when none was), the best score whose fold
    models agree (``Candidate.agrees``; the best ``SPREAD_CHECKS`` are checked in order of
    score), else the best score (ties: fewer RBFs). ``grid_size``: the candidates of the
    whole grid."""

    candidates: tuple[Candidate, ...]
    chosen: Candidate
    folds: int = 0
    scheme: str = ""
    fed: str = "measured"
    grid_size: int = 0
    chosen_spread: dict[str, float] | None = None

    def table(self) -> list[str]:
        """The candidates looked at as text lines, the choice marked with ``*``."""
        lines = [f"  {len(self.candidates)} of the grid's {self.grid_size} candidates looked "
                 f"at (a coarse grid, then the neighbours of the best)",
                 f"  {'n_rbf':>5} {'ridge':>8} {'Fg %':>7} {'Fd %':>7} {'Fg rms N':>9} "
                 f"{'Fd rms N':>9} {'rho(Al) fit':>11} {'spread':>7}"]
        for c in self.candidates:
            mark = "*" if c is self.chosen else " "
            if c.error or c.skipped:
                why = f"failed: {c.error}" if c.error else \
                    f"rho(Al) fit {c.rho_fit:.4f}, {c.skipped}"
                lines.append(f"{mark} {c.n_rbf:>5} {c.ridge:>8.0e}  {why}")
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
                "grid_size": self.grid_size,
                "grid": [[c.n_rbf, c.ridge, _plain(c.fit[0]), _plain(c.fit[1]),
                          _plain(max(c.spread)) if c.spread is not None else None]
                         for c in self.candidates],
                "grid_columns": ["n_rbf", "ridge", "fit Fg %", "fit Fd %", "fold spread"]}


def _plain(x: float) -> float | None:
    return round(float(x), 2) if math.isfinite(x) else None


def _fold_models(d: RbfDictionary, sums: Sequence[FoldSums], ridge: float, dt: float,
                 inputs: tuple[str, ...]) -> tuple[list[DictionaryModel], float]:
    """Every fold's model of one candidate and the largest spectral radius of their LS fits."""
    models, rhos = [], []
    for s in sums:
        model, rho = s.model(d, ridge, dt, inputs)
        models.append(model)
        rhos.append(rho)
    return models, max(rhos)


def _score(n_rbf: int, ridge: float, models: Sequence[DictionaryModel], rho: float,
           tests: Sequence[Sequence[Any]], observer_config: Any) -> tuple[Candidate, list]:
    """The candidate's observer figures pooled over the folds' held-out records (``tests``,
    one list a fold), and its fold observers (kept for the spread check; empty when it
    failed)."""
    from evie_estimator.observers.factory import make_observer

    truth, pred, observers = [], [], []
    try:
        for model, test in zip(models, tests, strict=True):
            obs = make_observer(model, observer_config)
            observers.append(obs)
            for rec in test:
                est, _ = obs.run(rec.observed, rec.u)
                truth.append(rec.y[:, (_FG, _FD)])
                pred.append(est[:, (_FG, _FD)])
    except (ValueError, np.linalg.LinAlgError) as exc:  # the observer's design errors
        return Candidate(n_rbf, ridge, rho_fit=rho, error=str(exc).splitlines()[0][:120]), []
    p = np.vstack(pred)
    if not np.all(np.isfinite(p)):
        return Candidate(n_rbf, ridge, rho_fit=rho, error="non-finite estimates"), []
    f = error_figures(np.vstack(truth), p)
    return Candidate(n_rbf, ridge, (float(f["fit"][0]), float(f["fit"][1])),
                     (float(f["rms"][0]), float(f["rms"][1])), rho), observers


class _Grid:
    """The candidates of a search, scored on demand: each RBF count's dictionary and fold
    sums are built the first time one of its candidates is needed, and each candidate is
    scored once (its fold observers kept for the spread check)."""

    def __init__(self, records: Sequence[Any], folds: Sequence[Fold], dt: float,
                 n_rbfs: Sequence[int], ridges: Sequence[float], inputs: tuple[str, ...],
                 observer_config: Any, dictionary_options: dict) -> None:
        self.records, self.folds, self.dt, self.inputs = records, folds, dt, inputs
        self.n_rbfs, self.ridges = [int(q) for q in n_rbfs], [float(r) for r in ridges]
        self.cfg, self.options = observer_config, dictionary_options
        self.dictionaries: dict[int, RbfDictionary] = {}
        self.sums: dict[int, list[FoldSums]] = {}
        self.candidates: dict[tuple[int, int], Candidate] = {}
        self.observers: dict[tuple[int, int], list] = {}
        self.fallback = False  # score stabilised candidates too (no stable one was found)
        self.tests = [fold.test for fold in folds]

    def _sums(self, q: int) -> tuple[RbfDictionary, list[FoldSums]]:
        if q not in self.sums:
            d = self.dictionaries[q] = dictionary_for(self.records, q, inputs=self.inputs,
                                                      **self.options)
            self.sums[q] = fold_sums(d, self.records, self.folds, self.inputs)
        return self.dictionaries[q], self.sums[q]

    def visit(self, cell: tuple[int, int]) -> Candidate:
        """The candidate of grid cell ``(i_rbf, i_ridge)``: scored, or (stabilised in a fold
        while stable ones exist) only solved."""
        if cell in self.candidates and not (self.fallback and self.candidates[cell].skipped):
            return self.candidates[cell]
        q, ridge = self.n_rbfs[cell[0]], self.ridges[cell[1]]
        d, sums = self._sums(q)
        try:
            models, rho = _fold_models(d, sums, ridge, self.dt, self.inputs)
        except (ValueError, np.linalg.LinAlgError) as exc:  # e.g. a Q not semi-definite
            c = self.candidates[cell] = Candidate(q, ridge,
                                                  error=str(exc).splitlines()[0][:120])
            return c
        if rho >= STABLE_RADIUS and not self.fallback:
            c = Candidate(q, ridge, rho_fit=rho, skipped="stabilised in a fold: not scored")
        else:
            c, self.observers[cell] = _score(q, ridge, models, rho, self.tests, self.cfg)
        self.candidates[cell] = c
        return c

    def neighbours(self, cell: tuple[int, int]) -> list[tuple[int, int]]:
        i, j = cell
        out = [(i + di, j + dj) for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1))]
        return [(a, b) for a, b in out if 0 <= a < len(self.n_rbfs) and 0 <= b < len(self.ridges)]

    def scored(self) -> list[tuple[tuple[int, int], Candidate]]:
        return [(k, c) for k, c in self.candidates.items() if not c.error and not c.skipped]


def coarse_cells(n_rbfs: int, n_ridges: int) -> list[tuple[int, int]]:
    """The first cells a search scores (``search_dictionary``): every second RBF count from
    the fewest and every second ridge from the largest (the simplest end of each axis is
    always among them), each axis whole when it has three values or fewer."""
    rows = range(n_rbfs) if n_rbfs <= 3 else range(0, n_rbfs, 2)
    cols = range(n_ridges) if n_ridges <= 3 else range(n_ridges - 1, -1, -2)
    return [(i, j) for i in rows for j in sorted(cols)]


def _visit_all(grid: _Grid, cells: Sequence[tuple[int, int]]) -> None:
    """Visit ``cells``; when none could be scored as stable, score them all anyway."""
    for cell in cells:
        grid.visit(cell)
    if not grid.scored():
        grid.fallback = True
        for cell in list(grid.candidates):
            grid.visit(cell)


def _climb(grid: _Grid, key: Any) -> None:
    """Score the coarse cells, then the unscored neighbours of the best cell until the best
    has none left (a hill climb on ``key`` over the whole grid)."""
    _visit_all(grid, coarse_cells(len(grid.n_rbfs), len(grid.ridges)))
    while grid.scored():
        best, _ = max(grid.scored(), key=lambda kc: key(kc[1]))
        fresh = [n for n in grid.neighbours(best) if n not in grid.candidates]
        if not fresh:
            return
        for cell in fresh:
            grid.visit(cell)


def search_dictionary(records: Sequence[Any], folds: Sequence[Fold], *, dt: float,
                      n_rbfs: Sequence[int] = N_RBF_GRID,
                      ridges: Sequence[float] = RIDGE_GRID, observer_config: Any = None,
                      inputs: Sequence[str] = INPUTS, scheme: str = "",
                      **dictionary_options: Any) -> Search:
    """Score ``(n_rbf, ridge)`` candidates of the grid on ``folds`` and choose the best
    (module docstring).

    Parameters
    ----------
    records : sequence of Record
        All estimation records (the dictionary of each RBF count is built from them).
    folds : sequence of Fold
        Cross-validation folds over the same records (``validation.make_folds``).
    dt : float
        Sample time [s].
    n_rbfs, ridges : sequences
        The grid (in increasing order: neighbours in it are neighbours in the climb).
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

    cfg = observer_config or ObserverConfig()
    grid = _Grid(records, folds, dt, n_rbfs, ridges, tuple(inputs), cfg, dictionary_options)

    def key(c: Candidate) -> tuple:
        # A better score first; ties: fewer RBFs, then the larger ridge.
        return (round(c.score, 6), -c.n_rbf, c.ridge)

    held_seconds = sum(len(r) for f in folds for r in f.test) * dt
    if held_seconds <= WHOLE_GRID_SECONDS:
        _visit_all(grid, [(i, j) for i in range(len(grid.n_rbfs))
                          for j in range(len(grid.ridges))])
    else:
        _climb(grid, key)
    scored = grid.scored()
    if not scored:
        out = list(grid.candidates.values())
        raise IdentificationError("no dictionary candidate could be validated: "
                                  + "; ".join(f"{c.n_rbf} RBFs, ridge {c.ridge:g}: "
                                              f"{c.error or c.skipped}" for c in out[:3]))
    ranked = sorted(scored, key=lambda kc: key(kc[1]), reverse=True)
    held = [r for fold in folds for r in fold.test if len(r) >= 3]
    spreads = {}
    for cell, c in ranked[:SPREAD_CHECKS]:
        spreads[cell] = observer_spread(grid.observers[cell], held)
        grid.candidates[cell] = replace(c, spread=(float(spreads[cell][_FG]),
                                                   float(spreads[cell][_FD])))
        if grid.candidates[cell].agrees:
            break
    checked = [cell for cell in spreads]
    chosen = next((cell for cell in checked if grid.candidates[cell].agrees), checked[0])
    order = sorted(grid.candidates)
    return Search(tuple(grid.candidates[cell] for cell in order), grid.candidates[chosen],
                  len(folds), scheme, observer_feed([r for f in folds for r in f.test]),
                  grid_size=len(grid.n_rbfs) * len(grid.ridges),
                  chosen_spread={o: float(v) for o, v in zip(OUTPUTS, spreads[chosen],
                                                            strict=True)})
