"""The acceptance gates of ``identify``: what it refuses to write, and the notes of what passed.

A form to be written is refused when its lifted ``Al`` is unstable (``check_stability``),
when its prediction diverged on held-out data (``check_finite``) or, for the dictionary
form, when it validates too poorly or its fold models disagree (``check_weak``); the flags
``allow_unstable`` and ``allow_weak`` write it anyway, with a note saying so.
"""

from __future__ import annotations

import math

from evie_estimator.errors import UnstableModelError, WeakModelError
from evie_estimator.identification.dictionary_fit import STABLE_RADIUS, spectral_radius
from evie_estimator.identification.validation import SPREAD_LIMIT

__all__ = ["WEAK_FLOORS", "SPREAD_LIMIT", "check_form", "check_stability", "check_finite",
           "check_weak"]

#: Figures of the written form that must be finite (a NaN one means a diverged prediction).
_CORE_FIGURES = ("observer", "one_step", "horizon")
#: Least validation figures of a dictionary model written without ``allow_weak``: observer
#: fit [%] on held-out data (measured: 40 s of excitation with 9 RBFs and more validates at
#: Fg 68 % and below, and its closed loop estimates Fd at -18 % and below).
WEAK_FLOORS = {"observer/ground_force": 80.0, "observer/drag_force": 50.0}


def check_form(models: dict, fits: dict, form: str, allow_unstable: bool,
               allow_weak: bool) -> list[str]:
    """Every refusal rule on the form to be written; the notes of what passed with a flag."""
    notes = check_stability(models, form, allow_unstable)
    notes += check_finite(fits[form], form, allow_unstable)
    if form == "dictionary":
        dm = models["dictionary"]
        what = f"{dm.dictionary.n_rbf} RBFs, ridge {dm.source['ridge']:g}"
        notes += check_weak(fits["dictionary"], allow_weak, what)
    return notes


def check_stability(models: dict, form: str, allow_unstable: bool) -> list[str]:
    """One line per stabilised or unstable form of ``models`` (keyed by ``MODEL_FORMS``).

    Raises
    ------
    UnstableModelError
        ``form`` (the one to be written) has ``rho(Al) >= 1`` and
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
        if name == form and not allow_unstable:
            raise UnstableModelError(
                f"refused: the {name} form's Al has spectral radius {rho:.3f} >= 1 (an "
                f"unstable model would drive the observer and the controller's design); "
                f"record more data or use fewer RBFs, or --allow-unstable to write it anyway")
        notes.append(f"unstable: the {name} form's Al has spectral radius {rho:.3f}"
                     + (" (written: --allow-unstable)" if name == form else
                        " (carried in the file; its observer form would inherit it)"))
    return notes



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

