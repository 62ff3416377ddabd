"""Benchmark: evie_estimator N4SID against nfoursid, SIPPY and one numpy QR of the Hankel matrix.

Plant-like data (inputs thrust and external force, outputs height, velocity, ground force and
drag force; horizon 20, order 4; N = 2k, 10k, 50k samples). The data come from
``evie_sim_node.open_loop.simulate_scenario`` (the nonlinear plant) when that package imports,
otherwise from a stand-in nonlinear film/drag model defined below; the script says which.

Each (method, N) runs in its own subprocess, so peak memory is that method's alone:

- time: best of up to 7 fits within about 15 s (wall clock; BLAS single-threaded by default,
  ``--threads`` to change, as the machine is shared and threads then mostly wait);
- peak MB (tracemalloc): largest Python/numpy allocation total during one fit;
- dRSS MB: growth of the process's peak resident set during the first fit (also counts
  LAPACK work space that tracemalloc cannot see);
- fit %: free-run NRMSE fit on a separate validation run (10k samples), the initial state by
  least squares on its first 1000 samples, averaged over the 4 outputs (Fg also shown).

The ratios to the QR bound and to SIPPY are taken from the evie worker, which times both
alongside its own fits (interleaved, best of each), so that load changing between workers on
the shared machine does not skew them; SIPPY's own worker is shown as well. The QR bound is:
build the block-Hankel matrix H^T (j x 2 i (m + l)) of the centred, scaled data and
``np.linalg.qr(H^T, mode="r")``, the least any QR-based N4SID must do; numpy's
default QR mode (Q and R, as nfoursid calls it) is shown for reference. Each worker runs under
an address-space cap (``--mem-limit-gb``, default 8), so a method that needs an N x N matrix
fails with a MemoryError line instead of exhausting the shared machine. Peers are
given the same centred, scaled data and their matrices are unscaled afterwards. A missing peer
is skipped with a line saying so. Install the peers (benchmark only, not project
dependencies): ``pip install nfoursid==1.0.2 sippy-unipi==1.0.1``.

Usage: ``python benchmarks/bench_n4sid.py [--sizes 2000 10000 50000] [--horizon 20]``
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

DT = 0.01
ORDER = 4
N_VALIDATION = 10_000
METHODS = ("evie", "nfoursid", "sippy", "qr_bound", "qr_reduced")
LABELS = {"evie": "evie_estimator n4sid", "nfoursid": "nfoursid 1.0.2",
          "sippy": "sippy-unipi 1.0.1 N4SID", "qr_bound": "numpy QR bound (R only)",
          "qr_reduced": "numpy QR, default (Q, R)"}
OUTPUTS = ("height", "velocity", "ground_force", "drag_force")


# ----------------------------------------------------------------------------------- data
def _excitation(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Pump voltage PRBS 12 +/- 1 V (holds 0.05..0.5 s) and external-force steps in
    [-0.3, 0.3] N (holds 0.1..1 s, half of them zero), one value per sample."""
    volts = np.empty(n)
    force = np.zeros(n)
    k, sign = 0, 1.0
    while k < n:
        hold = max(1, int(round(rng.uniform(0.05, 0.5) / DT)))
        volts[k:k + hold] = 12.0 + sign * 1.0
        sign, k = -sign, k + hold
    k = 0
    while k < n:
        hold = max(1, int(round(rng.uniform(0.1, 1.0) / DT)))
        force[k:k + hold] = rng.uniform(-0.3, 0.3) if rng.random() < 0.5 else 0.0
        k += hold
    return volts, force


def _plant_run(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    from evie_model.plant_params import PlantParams
    from evie_sim_node.open_loop import simulate_scenario

    volts, force = _excitation(n, np.random.default_rng(seed))
    r = simulate_scenario(PlantParams(), DT, (n - 1) * DT, volts, force, seed=seed)
    u = np.column_stack([r["thrust"], r["external_force"]])[:n]
    y = np.column_stack([r[k] for k in OUTPUTS])[:n]
    return u, y


def _standin_run(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Stand-in plant: Sz w' = -W + T + T phi(h) + Fd + F, phi a film/suction curve, squeeze
    film plus quadratic drag (docs/design.md defaults), RK4 at 1 ms, sampled every 10 ms."""
    volts, force = _excitation(n, np.random.default_rng(seed))
    thrust = 2.43e-3 * volts**2
    sz, w_net = 1.48, 0.56

    def phi(h):
        return 2.0 * np.exp(-h / 2.5e-3) - (h / 6e-3) * np.exp(1.0 - h / 6e-3)

    def drag(h, w):
        return -1.5e-7 / (h + 5e-4) ** 3 * w - 11.3 * abs(w) * w

    def f(x, T, F):
        h, w = x
        return np.array([w, (-w_net + T + T * phi(h) + drag(h, w) + F) / sz])

    x = np.array([1.5e-3, 0.0])
    y = np.empty((n, 4))
    sub, hstep = 10, DT / 10
    for k in range(n):
        T, F = thrust[k], force[k]
        y[k] = [x[0], x[1], T * phi(x[0]), drag(x[0], x[1])]
        for _ in range(sub):
            k1 = f(x, T, F)
            k2 = f(x + 0.5 * hstep * k1, T, F)
            k3 = f(x + 0.5 * hstep * k2, T, F)
            k4 = f(x + hstep * k3, T, F)
            x = x + hstep / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return np.column_stack([thrust, force]), y


def make_data(n_max: int, path: Path) -> str:
    try:
        import evie_sim_node.open_loop  # noqa: F401

        run, source = _plant_run, "evie_sim_node.open_loop.simulate_scenario (nonlinear plant)"
    except ImportError as exc:
        run, source = _standin_run, f"stand-in nonlinear model in this script ({exc})"
    u, y = run(n_max, seed=1)
    uv, yv = run(N_VALIDATION, seed=2)
    np.savez(path, u=u, y=y, uv=uv, yv=yv)
    return source


# --------------------------------------------------------------------------------- methods
def _scaled(u, y):
    mu, su, my, sy = u.mean(0), u.std(0), y.mean(0), y.std(0)
    return (u - mu) / su, (y - my) / sy, (mu, su, my, sy)


def _unscale(abcd, sc):
    A, B, C, D = (np.asarray(M, dtype=float) for M in abcd)
    mu, su, my, sy = sc
    return (A, B / su, sy[:, None] * C, sy[:, None] * D / su), mu, my


def fit_evie(u, y, horizon):
    from evie_estimator.identification.n4sid import n4sid

    r = n4sid(u, y, order=ORDER, horizon=horizon, feedthrough=True)
    return (r.A, r.B, r.C, r.D), r.u0, r.y0


def fit_nfoursid(u, y, horizon):
    import pandas as pd
    from nfoursid.nfoursid import NFourSID

    us, ys, sc = _scaled(u, y)
    cols_u = [f"u{k}" for k in range(u.shape[1])]
    cols_y = [f"y{k}" for k in range(y.shape[1])]
    df = pd.DataFrame(np.hstack([us, ys]), columns=cols_u + cols_y)
    nf = NFourSID(df, output_columns=cols_y, input_columns=cols_u, num_block_rows=horizon)
    nf.subspace_identification()
    ss, _ = nf.system_identification(rank=ORDER)
    return _unscale((ss.a, ss.b, ss.c, ss.d), sc)


def fit_sippy(u, y, horizon):
    import sippy_unipi

    us, ys, sc = _scaled(u, y)
    with contextlib.redirect_stdout(io.StringIO()):  # SIPPY prints progress
        s = sippy_unipi.system_identification(
            ys.T, us.T, "N4SID", SS_fixed_order=ORDER, SS_f=horizon, SS_D_required=True
        )
    return _unscale((s.A, s.B, s.C, s.D), sc)


def fit_qr_bound(u, y, horizon):
    us, ys, _ = _scaled(u, y)
    rows = 2 * horizon
    hu = np.lib.stride_tricks.sliding_window_view(us, rows, axis=0).transpose(0, 2, 1)
    hy = np.lib.stride_tricks.sliding_window_view(ys, rows, axis=0).transpose(0, 2, 1)
    H = np.hstack([hu.reshape(hu.shape[0], -1), hy.reshape(hy.shape[0], -1)])
    np.linalg.qr(H, mode="r")
    return None


FITS = {"evie": fit_evie, "nfoursid": fit_nfoursid, "sippy": fit_sippy,
        "qr_bound": fit_qr_bound}
PEER_MODULE = {"nfoursid": "nfoursid", "sippy": "sippy_unipi"}


def validation_fit(model, uv, yv) -> list[float]:
    from evie_model.linsys import estimate_initial_state, nrmse_fit, simulate

    (A, B, C, D), u0, y0 = model
    du, dy = uv - u0, yv - y0
    x0 = estimate_initial_state(A, B, C, D, du, dy, window=1000)
    return [float(f) for f in nrmse_fit(dy, simulate(A, B, C, D, du, x0))]


def fit_qr_reduced(u, y, horizon):
    """Reference only: numpy's default QR mode (Q and R) of the same matrix."""
    us, ys, _ = _scaled(u, y)
    rows = 2 * horizon
    hu = np.lib.stride_tricks.sliding_window_view(us, rows, axis=0).transpose(0, 2, 1)
    hy = np.lib.stride_tricks.sliding_window_view(ys, rows, axis=0).transpose(0, 2, 1)
    H = np.hstack([hu.reshape(hu.shape[0], -1), hy.reshape(hy.shape[0], -1)])
    np.linalg.qr(H)
    return None


FITS["qr_reduced"] = fit_qr_reduced
IMPORTS = {"evie": ["evie_estimator.identification.n4sid", "evie_model.linsys"],
           "nfoursid": ["pandas", "nfoursid.nfoursid"], "sippy": ["sippy_unipi"],
           "qr_bound": [], "qr_reduced": []}


def worker(method: str, n: int, horizon: int, data: Path, mem_limit_gb: float) -> dict:
    # A cap on address space turns a peer's N x N allocation into a MemoryError here instead
    # of pressing the shared machine into swapping or the OOM killer.
    limit = int(mem_limit_gb * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    for mod in IMPORTS[method]:  # import time is not fit time
        __import__(mod)
    d = np.load(data)
    u, y = d["u"][:n], d["y"][:n]
    fit = FITS[method]
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    try:
        model = fit(u, y, horizon)
    except MemoryError:
        return {"error": f"MemoryError above the {mem_limit_gb:g} GB cap"}
    times = [time.perf_counter() - t0]
    d_rss = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024.0
    # Best of up to 7 runs within about 15 s: the machine is shared, the minimum is the
    # least disturbed figure. For evie the QR bound is timed in between, in the same
    # process, so the ratio of the two is not skewed by load changing between workers.
    # SIPPY is timed alongside too (when installed), for the same reason: the speed target is
    # a ratio, and two workers minutes apart on a shared machine see different loads.
    peers = {"qr_bound": fit_qr_bound}
    if method == "evie" and _import_error("sippy_unipi") is None:
        peers["sippy"] = fit_sippy
        fit_sippy(u, y, horizon)  # warm-up: first-call costs are not fit time
    peer_times: dict[str, list[float]] = {name: [] for name in peers}
    while len(times) < 7 and sum(times) + sum(map(sum, peer_times.values())) < 15.0:
        if method == "evie":
            for name, peer in peers.items():
                t0 = time.perf_counter()
                peer(u, y, horizon)
                peer_times[name].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        fit(u, y, horizon)
        times.append(time.perf_counter() - t0)
    tracemalloc.start()
    fit(u, y, horizon)
    peak = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    fits = validation_fit(model, d["uv"], d["yv"]) if model is not None else None
    return {"time": min(times), "median": float(np.median(times)), "runs": len(times),
            "peak_mb": peak, "drss_mb": d_rss, "fits": fits,
            "bound_interleaved": min(peer_times["qr_bound"]) if method == "evie" else None,
            "sippy_interleaved": (min(peer_times["sippy"]) if "sippy" in peer_times
                                  and peer_times["sippy"] else None)}


def _import_error(module: str) -> ImportError | None:
    """Why ``module`` does not import, or None when it does."""
    try:
        __import__(module)
    except ImportError as exc:
        return exc
    return None


# ------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[2000, 10000, 50000])
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--timeout", type=float, default=900.0, help="per case [s]")
    ap.add_argument("--threads", type=int, default=1,
                    help="BLAS threads per worker (default 1: steadier on a shared machine)")
    ap.add_argument("--mem-limit-gb", type=float, default=8.0,
                    help="address-space cap per worker [GB]")
    ap.add_argument("--worker", nargs=3, metavar=("METHOD", "N", "DATA"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        method, n, data = args.worker
        print(json.dumps(worker(method, int(n), args.horizon, Path(data), args.mem_limit_gb)))
        return 0

    available = {}
    for method in METHODS:
        exc = _import_error(PEER_MODULE[method]) if method in PEER_MODULE else None
        available[method] = exc is None
        if exc is not None:
            print(f"SKIP {LABELS[method]}: not installed ({exc}); "
                  "pip install nfoursid==1.0.2 sippy-unipi==1.0.1 to include it")

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data.npz"
        t0 = time.perf_counter()
        source = make_data(max(args.sizes), data)
        print(f"data: {source}; {max(args.sizes)} estimation + {N_VALIDATION} validation "
              f"samples at dt = {DT} s, generated in {time.perf_counter() - t0:.1f} s")
        print(f"inputs (thrust, external_force), outputs {OUTPUTS}; order {ORDER}, "
              f"horizon {args.horizon}; {os.cpu_count()} CPUs (shared), {args.threads} BLAS "
              f"thread(s) per worker, {args.mem_limit_gb:g} GB cap per worker\n")
        env = dict(os.environ)
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = str(args.threads)
        results: dict[tuple[str, int], dict | str] = {}
        for n in args.sizes:
            for method in METHODS:
                if not available[method]:
                    continue
                cmd = [sys.executable, __file__, "--horizon", str(args.horizon),
                       "--mem-limit-gb", str(args.mem_limit_gb),
                       "--worker", method, str(n), str(data)]
                try:
                    proc = subprocess.run(cmd, capture_output=True, text=True, env=env,
                                          timeout=args.timeout, check=False)
                except subprocess.TimeoutExpired:
                    results[(method, n)] = f"timeout > {args.timeout:.0f} s"
                    continue
                lines = proc.stdout.strip().splitlines()
                if proc.returncode != 0 or not lines:
                    err = (proc.stderr.strip().splitlines() or ["no output"])[-1]
                    results[(method, n)] = f"failed: {err[:80]}"
                    continue
                out = json.loads(lines[-1])
                results[(method, n)] = out if "error" not in out else f"failed: {out['error']}"
                print(f"  done {LABELS[method]} N={n}", file=sys.stderr, flush=True)

    header = (f"{'method':<26}{'N':>7}{'time s':>10}{'peak MB':>10}{'dRSS MB':>10}"
              f"{'fit %':>8}{'fit Fg %':>10}{'vs QR':>8}{'vs SIPPY':>10}")
    print(header)
    print("-" * len(header))
    for n in args.sizes:
        bound = results.get(("qr_bound", n))
        sippy = results.get(("sippy", n))
        for method in METHODS:
            r = results.get((method, n))
            if r is None:
                continue
            if isinstance(r, str):
                print(f"{LABELS[method]:<26}{n:>7}  {r}")
                continue
            fits = r["fits"]
            fit_s = f"{np.mean(fits):8.2f}{fits[2]:10.2f}" if fits else f"{'-':>8}{'-':>10}"
            ref = r.get("bound_interleaved") or (bound["time"] if isinstance(bound, dict)
                                                 else None)
            vs_qr = f"{r['time'] / ref:7.2f}x" if ref else f"{'-':>8}"
            vs_sippy = (f"{sippy['time'] / r['time']:8.1f}x" if isinstance(sippy, dict)
                        and method != "sippy" else f"{'-':>10}")
            print(f"{LABELS[method]:<26}{n:>7}{r['time']:10.3f}{r['peak_mb']:10.1f}"
                  f"{r['drss_mb']:10.1f}{fit_s}{vs_qr}{vs_sippy}")
        print()
    print("vs QR: time / QR-bound time of its own worker (target <= 1); vs SIPPY: SIPPY time "
          "/ this time (target >= 5); fit %: mean over the 4 outputs (target >= both peers);")
    print("peak MB: tracemalloc peak during one fit; dRSS MB: growth of the worker's peak RSS "
          "in the first fit (0 = fits in memory the process already had)\n")

    # Targets, stated per size.
    for n in args.sizes:
        ev = results.get(("evie", n))
        if not isinstance(ev, dict):
            continue
        notes = []
        if ev.get("bound_interleaved"):
            b = ev["bound_interleaved"]
            verdict = "met" if ev["time"] <= b else "MISSED"
            notes.append(f"time {ev['time'] / b:.2f}x the QR bound timed alongside "
                         f"({ev['time']:.3f} vs {b:.3f} s, {verdict})")
        sippy = results.get(("sippy", n))
        if ev.get("sippy_interleaved"):
            ratio = ev["sippy_interleaved"] / ev["time"]
            notes.append(f"{ratio:.1f}x faster than SIPPY timed alongside "
                         f"({'met' if ratio >= 5 else 'MISSED'})")
        if isinstance(sippy, dict):
            ratio = sippy["time"] / ev["time"]
            notes.append(f"{ratio:.1f}x vs SIPPY's own worker")
        for peer in ("nfoursid", "sippy"):
            p = results.get((peer, n))
            if isinstance(p, dict) and p["fits"]:
                diff = np.mean(ev["fits"]) - np.mean(p["fits"])
                notes.append(f"fit {diff:+.3f} pts vs {peer} ({'met' if diff >= 0 else 'MISSED'})")
        print(f"N = {n}: " + "; ".join(notes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
