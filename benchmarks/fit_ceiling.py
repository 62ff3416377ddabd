"""How well can any linear observer estimate Fg and Fd on the excitation data?

The lifted observer's estimate of ``Fg`` and ``Fd`` at sample k is a causal, time-invariant
linear function of the measured heights and velocities and of the inputs up to k. The best
such function with a memory of L samples is a least-squares FIR fit; fitted on the
validation data itself (in-sample) it is an upper bound for that class on those data: no
linear observer with that memory, however identified or tuned, fits them better.

For each case this prints (NRMSE fit %, validation part = the last 25 %):

- ``observer``: the shipped pipeline, N4SID on the first 75 % (truth outputs, as
  ``identify`` reads /evie/truth), lifted with feedthrough, steady-state Kalman observer fed
  the height and velocity only;
- ``linear``: the in-sample FIR bound, memory ``--memory`` seconds (at most 250 samples);
- ``banded``: FIR estimators with 10 ms of memory (2 samples at 100 Hz), one per height
  band (``--bands`` edges in mm, chosen by the measured height), fitted on the first 75 %
  and scored on the rest: what a height-scheduled bank of linear models could reach (a
  realistic figure, not a bound).

Cases: model rate 100 Hz and 1 kHz, each with the true height and velocity and with the
simulator's sensor noise (sigma 0.05 mm, 2 mm/s). The data are the shipped excitation
scenario (``evie_bringup/scenarios/excitation.yaml``: voltage steps and dither, pushes,
net weight) run by the simulator core, without ROS.

Run: python benchmarks/fit_ceiling.py [--memory S] [--bands MM,MM,...]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from evaluation import scenario_excitation, scenario_params
from numpy.lib.stride_tricks import sliding_window_view

from evie_bringup.runners.scenario import excitation_voltage, load_scenario
from evie_estimator.identification.pipeline import identify
from evie_estimator.identification.records import records_from_arrays
from evie_estimator.observers.lifted_observer import LiftedObserver
from evie_model.lifted import OUTPUTS
from evie_model.linsys import nrmse_fit
from evie_model.plant_params import PlantParams

SCENARIO = (Path(__file__).resolve().parents[1] / "ros2_ws" / "src" / "evie_bringup"
            / "scenarios" / "excitation.yaml")
FORCES = (OUTPUTS.index("ground_force"), OUTPUTS.index("drag_force"))
HOLDOUT = 0.25
CHUNK = 4096
# [s] of the banded estimators (at 1 kHz, 5 to 20 ms all score within 1.5 points)
BANDED_MEMORY = 0.01
MAX_LAGS = 250  # 1 kHz: 0.25 s; more makes the QR of 4 L + 1 columns slow


def plant_params(scenario) -> PlantParams:
    """The plant of a scenario (``evaluation.scenario_params`` (benchmarks/evaluation.py))."""
    return scenario_params(scenario)


def excitation_run(dt: float, path: Path = SCENARIO) -> dict:
    """The excitation scenario (default: the shipped one) simulated at sample time ``dt``
    [s] (core, no ROS)."""
    sc = load_scenario(path)
    return scenario_excitation(sc, excitation_voltage(sc), dt)


def _fit_from_residuals(ss_res: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Fit % (as ``linsys.nrmse_fit``) from residual sums of squares and the truth columns."""
    return 100.0 * (1.0 - np.sqrt(ss_res) / np.linalg.norm(y - y.mean(axis=0), axis=0))


def _scaling(signals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation per column (1 for a constant column)."""
    std = signals.std(axis=0)
    return signals.mean(axis=0), np.where(std > 0, std, 1.0)


def _windows(signals: np.ndarray, lags: int, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Sliding windows ``(N - L + 1, s, L)`` of the standardised signals (a view)."""
    return sliding_window_view((signals - mean) / std, lags, axis=0)


def _rows(windows: np.ndarray, start: int, stop: int) -> np.ndarray:
    return np.hstack([windows[start:stop].reshape(stop - start, -1),
                      np.ones((stop - start, 1))])


def fir_bound(signals: np.ndarray, target: np.ndarray, lags: int) -> np.ndarray:
    """In-sample least-squares fit % of ``target`` by one FIR estimator on ``signals``.

    The estimate at k is linear in the signal rows k-L+1 .. k (``lags`` = L) plus a
    constant; fitted on the same data it is scored on, this is an upper bound for every
    linear time-invariant estimator with that memory on those data. Computed by a QR of
    ``[F | Y]`` accumulated chunk by chunk (the lagged columns are too collinear for normal
    equations): the residual norm of target j is the norm of column j of the ``Y`` block
    below the ``F`` rows of R.
    """
    win = _windows(signals, lags, *_scaling(signals))
    y = target[lags - 1:]
    p = win.shape[1] * lags + 1
    R = np.zeros((0, p + y.shape[1]))
    for start in range(0, len(y), CHUNK):
        stop = min(start + CHUNK, len(y))
        R = np.linalg.qr(np.vstack([R, np.hstack([_rows(win, start, stop), y[start:stop]])]),
                         mode="r")
    return _fit_from_residuals(np.sum(R[p:, p:] ** 2, axis=0), y)


def banded_fit(train: tuple[np.ndarray, np.ndarray, np.ndarray],
               test: tuple[np.ndarray, np.ndarray, np.ndarray],
               lags: int, n_bands: int) -> np.ndarray:
    """Fit % on ``test`` of FIR estimators fitted on ``train``, one per height band.

    Each of ``train`` and ``test`` is ``(signals (N, s), target (N, t), band (N,) int)``:
    the regressors at each sample (measured h, w and the inputs), what to estimate (Fg, Fd
    [N]) and the height band of the sample. Held out, so a realistic figure for a
    height-scheduled bank, not a bound.
    """
    mean, std = _scaling(train[0])
    win = _windows(train[0], lags, mean, std)
    y, band = train[1][lags - 1:], train[2][lags - 1:]
    p = win.shape[1] * lags + 1
    gram = np.zeros((n_bands, p, p))
    cross = np.zeros((n_bands, p, y.shape[1]))
    for start in range(0, len(y), CHUNK):
        stop = min(start + CHUNK, len(y))
        F, Y, b = _rows(win, start, stop), y[start:stop], band[start:stop]
        for j in np.unique(b):
            gram[j] += F[b == j].T @ F[b == j]
            cross[j] += F[b == j].T @ Y[b == j]
    # A small ridge keeps sparsely visited bands (contact) from blowing up on new data.
    ridge = 1e-6 * np.trace(gram, axis1=1, axis2=2)[:, None, None] / p * np.eye(p)
    weights = np.linalg.solve(gram + ridge + 1e-12 * np.eye(p), cross)
    win = _windows(test[0], lags, mean, std)
    y, band = test[1][lags - 1:], test[2][lags - 1:]
    ss_res = np.zeros(y.shape[1])
    for start in range(0, len(y), CHUNK):
        stop = min(start + CHUNK, len(y))
        pred = np.einsum("np,npt->nt", _rows(win, start, stop), weights[band[start:stop]])
        ss_res += np.sum((y[start:stop] - pred) ** 2, axis=0)
    return _fit_from_residuals(ss_res, y)


def case(run: dict, dt: float, noisy: bool, memory: float, edges: np.ndarray) -> list[float]:
    """Observer fit, the linear bound and the banded hold-out fit, Fg and Fd, for one run [%]."""
    y = np.column_stack([run[name] for name in OUTPUTS])
    # Sample-indexed as /evie/truth (docs/conventions.md): identify reads them as they are.
    recs = records_from_arrays(run["t"], run["voltage"], run["external_force"], y)
    ident = identify(recs, dt=dt, holdout=HOLDOUT, form="feedthrough")
    est, val = ident.estimation[0], ident.validation[0]
    meas = (np.column_stack([run["meas_height"], run["meas_velocity"]]) if noisy
            else y[:, :2])
    first = len(run["t"]) - len(est) - len(val)  # samples before the first known voltage
    ym_est = meas[first:first + len(est)]
    ym_val = meas[first + len(est):]
    X, _ = LiftedObserver(ident.model).run(ym_val, val.u)
    truth = val.y[:, FORCES]
    obs = nrmse_fit(truth, X[:, FORCES])
    lags = min(max(2, int(round(memory / dt))), MAX_LAGS)

    def data(ym: np.ndarray, rec, banded: bool) -> tuple:
        band = np.searchsorted(edges, ym[:, 0]) if banded else np.zeros(len(ym), dtype=int)
        return np.column_stack([ym, rec.u]), rec.y[:, FORCES], band

    linear = fir_bound(*data(ym_val, val, False)[:2], lags)
    short = max(2, int(round(BANDED_MEMORY / dt)))
    banded = banded_fit(data(ym_est, est, True), data(ym_val, val, True), short, len(edges) + 1)
    return [*obs, *linear, *banded, lags]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--memory", type=float, default=1.0,
                    help=f"FIR memory [s] of the linear bound (default 1; at most {MAX_LAGS} "
                         "samples)")
    ap.add_argument("--bands", default="0.25,0.5,0.75,1,1.25,1.5,2,2.5,3,4,5",
                    help="height band edges [mm] of the banded bound")
    args = ap.parse_args(argv)
    edges = np.array([float(e) for e in args.bands.split(",")]) * 1e-3
    print(f"excitation scenario {SCENARIO.name}; fit % NRMSE on the last {HOLDOUT:.0%} "
          f"(validation); banded: {len(edges) + 1} height bands, "
          f"{BANDED_MEMORY * 1e3:g} ms memory (at least 2 samples)")
    head = ("observer Fg", "observer Fd", "linear Fg", "linear Fd", "banded Fg", "banded Fd")
    print(f"{'rate':>7} {'h, w fed':>9} " + " ".join(f"{h:>11}" for h in head)
          + "  lin. memory  [s]")
    for dt in (0.01, 0.001):
        run = excitation_run(dt)
        for noisy in (False, True):
            t0 = time.perf_counter()
            *row, lags = case(run, dt, noisy, args.memory, edges)
            print(f"{1 / dt:5.0f}Hz {'noisy' if noisy else 'true':>9} "
                  + " ".join(f"{v:11.1f}" for v in row)
                  + f"  {lags:4d} x {dt * 1e3:g} ms  {time.perf_counter() - t0:.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
