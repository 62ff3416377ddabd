"""The text report of ``identify``: how it validated, every form side by side, the dictionary
and its search, the notes, the data verdict, and N4SID's singular values and eigenvalues."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from evie_estimator.identification.dictionary_fit import spectral_radius
from evie_estimator.identification.dictionary_search import Search
from evie_model.dictionary_model import DictionaryModel
from evie_model.lifted import OUTPUTS

if TYPE_CHECKING:
    from evie_estimator.identification.pipeline import Identification

__all__ = ["FORM_LABELS", "format_report"]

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
        f"{src['k_thrust']:.4g} N/V^2; model written: {ident.form} form", ""]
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
    lifted = "paper" if ident.form == "paper" else "feedthrough"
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
