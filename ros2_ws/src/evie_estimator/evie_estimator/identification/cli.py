"""``ros2 run evie_estimator identify``: bags in, lifted model file and fit report out."""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main", "build_parser", "write_plots"]

_DESCRIPTION = """\
Identify the ground-effect model from bags: /evie/truth gives the outputs
[height, velocity, ground_force, drag_force] and the external force, /evie/pump_cmd the pump
voltage (thrust input k_T V^2), /evie/state the sensors' height and velocity (what the
observer node is fed). Every form is identified from the same data: the dictionary-lifted
model (state [h, w, Fg, Fd, g(h, w, thrust)] with a generic dictionary of Gaussian RBFs in
height times {1, thrust, velocity}; EDMDc least squares or N4SID, --method), the lifted N4SID
model (order 4) with feedthrough D, and the paper's D = 0 form. The form --form asks for is
written to -o MODEL.yaml.

Validation is run as the node runs: each form's observer is fed the measured height and
velocity of data it was not fitted on (--folds-fold cross-validation: whole bags held out
when there are at least as many bags as folds, otherwise contiguous blocks of every bag), and
the report gives its Fg and Fd fit, its error in newtons (RMS and 95th percentile), one-step
and 1 s ahead prediction. The dictionary's RBF count and ridge are chosen by that validation
from a grid (the table is printed) unless --n-rbf or --ridge fixes them. A least-squares fit
whose Al is unstable is stabilised (eigenvalues projected, B refitted, one line says so); a
written form that is still unstable is refused unless --allow-unstable, and so is a
dictionary model that validates below Fg 80 % or Fd 50 %, or whose fold models disagree
(the data do not determine it), unless --allow-weak. The report ends with a verdict on the
data: what they cover and what to record when they are not enough."""


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    from evie_estimator.identification.dictionary_search import N_RBF_GRID, RIDGE_GRID
    from evie_estimator.identification.pipeline import MODEL_FORMS
    from evie_estimator.identification.records import DEFAULT_K_THRUST
    from evie_estimator.identification.validation import DEFAULT_FOLDS
    from evie_model.dictionary_model import METHODS

    p = argparse.ArgumentParser(prog="identify", description=_DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bags", nargs="+", metavar="BAG.mcap", help="estimation bag(s)")
    p.add_argument("-o", "--output", required=True, metavar="MODEL.yaml",
                   help="model file to write (atomically)")
    p.add_argument("--order", type=int, default=4,
                   help="N4SID order; must equal the 4 outputs to lift (default 4)")
    p.add_argument("--dt", type=float, default=0.01, help="model sample time [s] (0.01)")
    p.add_argument("--horizon", type=int, default=None,
                   help="N4SID block rows i (default: chosen from the data)")
    p.add_argument("--form", "--lifting", dest="form", choices=MODEL_FORMS, default=None,
                   help="form written: dictionary (default), feedthrough (lifted N4SID with "
                        "D) or paper (D = 0), as the observer's parameter form names them "
                        "(--lifting: its former name)")
    p.add_argument("--method", choices=METHODS, default="edmdc",
                   help="identification of the dictionary form: edmdc (least squares, "
                        "default) or n4sid (observables as extra outputs)")
    p.add_argument("--n-rbf", type=int, default=None,
                   help="RBFs of the dictionary (default: chosen by validation from "
                        f"{', '.join(map(str, N_RBF_GRID))})")
    p.add_argument("--ridge", type=float, default=None,
                   help="EDMDc ridge, relative (default: chosen by validation from "
                        f"{', '.join(f'{r:g}' for r in RIDGE_GRID)})")
    p.add_argument("--feedthrough", action=argparse.BooleanOptionalAction, default=None,
                   help="former switch between the lifted forms: --feedthrough is "
                        "--form feedthrough, --no-feedthrough --form paper")
    p.add_argument("--validate", nargs="+", metavar="BAG", default=None,
                   help="validation bag(s) instead of holding out part of the data")
    p.add_argument("--folds", type=int, default=DEFAULT_FOLDS,
                   help=f"cross-validation folds ({DEFAULT_FOLDS})")
    p.add_argument("--holdout", type=float, default=None,
                   help="validate on the last FRACTION of every bag instead of "
                        "cross-validating (the models are then fitted on the rest)")
    p.add_argument("--allow-weak", action="store_true",
                   help="write a dictionary model whose validation is too poor or whose "
                        "fold models disagree (refused otherwise, in one line)")
    p.add_argument("--allow-unstable", action="store_true",
                   help="write the requested form even when its Al is unstable (refused "
                        "otherwise)")
    p.add_argument("--k-thrust", type=float, default=DEFAULT_K_THRUST,
                   help=f"pump thrust coefficient k_T [N/V^2] ({DEFAULT_K_THRUST})")
    p.add_argument("--voltage-from", "--voltage-source", dest="voltage_from",
                   choices=("command", "applied"), default="command",
                   help="pump voltage from /evie/pump_cmd (default) or the truth's applied one "
                        "(--voltage-source: its former name)")
    p.add_argument("--accept-damaged", action="store_true",
                   help="identify from what a truncated or damaged bag still holds (refused "
                        "otherwise, with what was recovered)")
    p.add_argument("--plot", metavar="DIR", default=None, help="write PNG plots to DIR")
    p.add_argument("--namespace", default=None,
                   help="the robot to read from the bags (/NS/evie/...; default: each bag's "
                        "only robot)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; returns the exit code (0 ok, 2 bad input or data)."""
    from evie_estimator.blas_threads import limit_blas_threads

    limit_blas_threads()  # before numpy loads (the parser's imports load it)
    from evie_bag import BagError
    from evie_estimator.errors import IdentificationError
    from evie_estimator.identification.pipeline import identify
    from evie_estimator.identification.records import read_bag
    from evie_estimator.identification.report import format_report
    from evie_model.errors import EvieModelError
    from evie_model.model_file import save_model

    args = build_parser().parse_args(argv)
    argv_list = list(sys.argv[1:] if argv is None else argv)
    try:
        def records_of(bags):
            return [r for bag in bags for r in read_bag(
                bag, k_thrust=args.k_thrust, voltage_from=args.voltage_from,
                accept_damaged=args.accept_damaged, namespace=args.namespace)]

        records = records_of(args.bags)
        validation = records_of(args.validate) if args.validate else None
        source = {
            "command": "ros2 run evie_estimator identify " + shlex.join(argv_list),
            "bags": [str(Path(b)) for b in args.bags],
            "validation_bags": [str(Path(b)) for b in args.validate or []],
            "voltage_from": args.voltage_from,
        }
        form = args.form
        if form is None:
            form = ("dictionary" if args.feedthrough is None
                    else "feedthrough" if args.feedthrough else "paper")
        ident = identify(records, dt=args.dt, order=args.order, horizon=args.horizon,
                         form=form, method=args.method,
                         dictionary_options={"n_rbf": args.n_rbf, "ridge": args.ridge},
                         holdout=args.holdout, validation=validation, folds=args.folds,
                         k_thrust=args.k_thrust, source=source,
                         allow_unstable=args.allow_unstable, allow_weak=args.allow_weak)
        save_model(ident.model, args.output)
        print(format_report(ident))
        print(f"\nmodel written to {args.output} ({form} form)")
        if args.plot:
            for path in write_plots(ident, Path(args.plot)):
                print(f"plot {path}")
    except (IdentificationError, EvieModelError, BagError, OSError, ValueError) as exc:
        # EvieModelError: the model forms and their file (evie_model); ValueError covers the
        # observer's design errors; everything named says what to change.
        print(f"identify: {exc}", file=sys.stderr)
        return 2
    return 0


def write_plots(ident, folder: Path) -> list[Path]:
    """PNG plots of an :class:`~evie_estimator.identification.pipeline.Identification` into
    ``folder``.

    ``observer.png``: validation ground and drag force, truth and the observer estimate of
    every form; ``simulation.png``: all four outputs, truth and free run (exact form);
    ``singular_values.png`` and ``eigenvalues.png``.
    """
    import matplotlib

    matplotlib.use("Agg")

    folder.mkdir(parents=True, exist_ok=True)
    rec = max(ident.validation, key=len)
    t = rec.t - rec.t[0]
    return [_plot_observer(ident, rec, t, folder / "observer.png"),
            _plot_simulation(ident, rec, t, folder / "simulation.png"),
            _plot_singular_values(ident, folder / "singular_values.png"),
            _plot_eigenvalues(ident, folder / "eigenvalues.png")]


def _plot_observer(ident, rec, t, path: Path) -> Path:
    """Ground and drag force of ``rec``: truth and every form's observer estimate."""
    import matplotlib.pyplot as plt

    from evie_estimator.identification.report import FORM_LABELS
    from evie_estimator.observers.factory import make_observer

    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    est = {FORM_LABELS[name]: make_observer(m).run(rec.observed, rec.u)[0]
           for name, (m, _) in ident.forms.items()}
    for ax, k, unit in ((axes[0], 2, "ground force [N]"), (axes[1], 3, "drag force [N]")):
        ax.plot(t, rec.y[:, k], "k", lw=1.2, label="truth")
        for name, X in est.items():
            ax.plot(t, X[:, k], lw=0.9, label=f"observer, {name}")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel(f"time [s] ({rec.name})")
    fig.suptitle("Observer estimates from the measured height and velocity (the final "
                 "models, fitted on all data)")
    return _save(fig, path)


def _plot_simulation(ident, rec, t, path: Path) -> Path:
    """The four outputs of ``rec``: truth and the exact form's free run."""
    import matplotlib.pyplot as plt

    from evie_model.lifted import OUTPUTS

    fig, axes = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    sim = ident.exact_model.simulate(rec.u, rec.y[0])
    for k, ax in enumerate(axes):
        ax.plot(t, rec.y[:, k], "k", lw=1.2, label="truth")
        ax.plot(t, sim[:, k], lw=0.9, label="free run, exact form")
        ax.set_ylabel(OUTPUTS[k])
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)


def _plot_singular_values(ident, path: Path) -> Path:
    """N4SID's singular values, with the order chosen."""
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(6, 4))
    sv = ident.result.singular_values
    ax.semilogy(np.arange(1, sv.size + 1), sv, "o-")
    ax.axvline(ident.result.order + 0.5, color="r", ls="--", label=f"order {ident.result.order}")
    ax.set_xlabel("index")
    ax.set_ylabel("singular value")
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, path)


def _plot_eigenvalues(ident, path: Path) -> Path:
    """Eigenvalues of Al of the exact and the paper's form, with the unit circle."""
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(5, 5))
    th = np.linspace(0, 2 * np.pi, 400)
    ax.plot(np.cos(th), np.sin(th), "k", lw=0.8)
    for name, m in (("exact", ident.exact_model), ("paper", ident.paper_model)):
        z = np.linalg.eigvals(m.Al)
        ax.plot(z.real, z.imag, "x" if name == "exact" else "+", ms=9, label=name)
    ax.set_aspect("equal")
    ax.set_title("eigenvalues of Al")
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    sys.exit(main())
