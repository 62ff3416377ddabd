"""The gap sensor's faults against the observer's measurement gate, in the shipped closed loop.

Every run is the shipped ``scenarios/closed_loop.yaml`` (30 s at 3 mm, a 5 N push into the
surface at 4 s, a 1.5 N push away at 8 s, setpoint steps, a buoyancy change; the observer
knows the applied force) through ``simulate``'s cores (``evie_bringup.runners.offline``) on
the shipped model, with ``sensor_faults`` added (issue 33's case):

- ``spikes``: 1 % of the 1 kHz readings off by +-5 mm (the driver's velocity is the slope of
  20 readings, so a fifth of the 100 Hz samples carry one);
- ``dropouts``: no echo for 100 ms, on average every 2 s of good readings;
- ``stuck``: the reading frozen for 0.5 s from 14 s;
- ``bias``: every reading 0.3 mm high from 4.15 s, just after the bump of the 5 N push;
- ``all``: the four together.

Figures, each against the fault-free run of the same seed: height error RMS against the
setpoint (and its ratio), time in contact (h < 0.2 mm), escape (h > 25 mm), Fg and Fd fit
[%] (and the points lost), the gate's counts, and the spike verdicts on samples whose window
held no bad reading ("false spikes"), in all and within a push (its start to 0.5 s after its
end). Then PASS/MISS on the targets of issue 33 for ``all``: no escape and no more contact,
height error RMS <= 1.3x, Fg and Fd within 5 points, no push judged a spike.

Where a target is missed, the benchmark measures why:

- the bias step: the Fg error it leaves against the plant's own ``Fg(h + 0.3 mm) - Fg(h)``
  at the true heights (the observer sees only the biased gap, and the controller holds that
  at the setpoint);
- the other faults: all of them but the bias step;
- the spikes: the same runs with an oracle gate that knows from /evie/truth which samples
  carry a spike and whether the height is the spike (what any gate could reach), and where
  the squared drag error lies (the 0.6 s of the 5 N push against the rest);
- the spread over other seeds (their own faults and noise), and the same with the force
  unknown to the observer.

Run: python benchmarks/bench_sensor_faults.py [--seeds 3 4 5] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from evie_bringup.analysis.metrics import Series, series_metrics
from evie_bringup.runners.offline import run_offline
from evie_bringup.runners.scenario import scenario_from_mapping
from evie_estimator.observers import measurement_gate
from evie_msgs.msg import GroundEffectEstimate, SimTruth
from evie_ros_common.stamps import stamp_ns

SCENARIO = (Path(__file__).resolve().parents[1]
            / "ros2_ws/src/evie_bringup/scenarios/closed_loop.yaml")
CASES: dict[str, dict[str, Any]] = {
    "spikes": {"spike_rate": 0.01, "spike_size": 0.005},
    "dropouts": {"dropout_rate": 0.5, "dropout_length": 0.1},
    "stuck": {"stuck": [{"time": 14.0, "duration": 0.5}]},
    "bias": {"bias": {"time": 4.15, "step": 0.0003}},
}
CASES["all"] = {k: v for case in CASES.values() for k, v in case.items()}
#: The observable faults together: what is lost beyond the bias step's share.
ALL_BUT_BIAS = {k: v for k, v in CASES["all"].items() if k != "bias"}
#: Fault bits of a sample whose reading was bad (a bias leaves the readings consistent).
BAD = SimTruth.SENSOR_SPIKE | SimTruth.SENSOR_DROPOUT | SimTruth.SENSOR_STUCK \
    | SimTruth.SENSOR_CAPPED
#: [s] after a push's end, its samples still count as the push's.
PUSH_TAIL = 0.5
COUNTS = measurement_gate.GATE_COUNTS


def _mapping(faults: dict[str, Any], seed: int | None, known: bool) -> dict[str, Any]:
    raw = yaml.safe_load(SCENARIO.read_text())
    raw = copy.deepcopy(raw)
    if faults:
        raw["sensor_faults"] = faults
    if seed is not None:
        raw["seed"] = seed
    if not known:
        raw["observer"] = {k: v for k, v in raw["observer"].items()
                           if k != "external_force_topic"}
    return raw


@contextlib.contextmanager
def _oracle(flags: dict[int, int], height_errors: dict[int, float]):
    """The gate replaced by one that knows from /evie/truth which samples carry a spike: it
    filters their height alone when the height is not the spike, else predicts them (and
    gates the rest as the real one)."""
    real = measurement_gate.MeasurementGate.filter

    def filter(self, obs, ym, u, stamp_ns, force=None):
        if flags.get(stamp_ns, 0) & SimTruth.SENSOR_SPIKE:
            self.kept = False
            if abs(height_errors.get(stamp_ns, 0.0)) < 1e-3:
                self.fresh = True
                return obs.update((ym[0], float(obs.prior(u)[1])), u)
            self.fresh = False
            return obs.predict(u)
        return real(self, obs, ym, u, stamp_ns, force)

    measurement_gate.MeasurementGate.filter = filter
    try:
        yield
    finally:
        measurement_gate.MeasurementGate.filter = real


def run(faults: dict[str, Any], seed: int | None = None, known: bool = True,
        oracle: bool = False, observer: dict[str, Any] | None = None) -> dict[str, Any]:
    """One closed loop and its figures."""
    raw = _mapping(faults, seed, known)
    raw["observer"] = {**raw["observer"], **(observer or {})}
    scenario = scenario_from_mapping(raw, SCENARIO)
    series = Series()
    flags: dict[int, int] = {}
    height_errors: dict[int, float] = {}
    fg: list[tuple[int, float, float, float, float, float]] = []
    statuses = {GroundEffectEstimate.STATUS_STALE: 0, GroundEffectEstimate.STATUS_DEGRADED: 0}

    def emit(topic: str, msg: Any, t_ns: int) -> None:
        if topic == "/evie/truth":
            s = stamp_ns(msg.header.stamp)
            flags[s] = msg.sensor_fault
            height_errors[s] = msg.measured_height_error
            series.truth.append((s, msg.height, msg.ground_force, msg.drag_force))
            fg.append((s, msg.height, msg.velocity, msg.pump_voltage, msg.ground_force,
                       msg.external_force))
        elif topic == "/evie/estimate":
            series.estimate.append((stamp_ns(msg.header.stamp), msg.ground_force,
                                    msg.drag_force, msg.status, msg.ground_force_std,
                                    msg.drag_force_std))
            if msg.status in statuses:
                statuses[msg.status] += 1
        elif topic == "/evie/state":
            series.state.append(msg.height)
        elif topic == "/evie/pump_cmd":
            series.command.append(msg.voltage)

    start = time.process_time()
    with _oracle(flags, height_errors) if oracle else contextlib.nullcontext():
        result = run_offline(scenario, emit, progress=False)
    cpu = time.process_time() - start
    pushes = [(p.time, p.time + p.duration) for p in scenario.pushes]
    m = series_metrics(series, dt=1.0 / scenario.rate_hz,
                    setpoints=[(s.time, s.height) for s in scenario.setpoints],
                    default_setpoint=3e-3, pushes=pushes, duration=scenario.duration,
                    voltage_limits=(0.0, 15.0), height_range=(-0.005, 0.2))
    gate = result.observer.gate
    false = [s * 1e-9 for s, kind in gate.recent
             if kind == "spike" and not flags.get(s, 0) & BAD]
    in_push = [t for t in false if any(a <= t <= b + PUSH_TAIL for a, b in pushes)]
    truth, est = series.arrays()
    return {**m, "counts": {k: result.observer.counts[k] for k in COUNTS},
            "stale": statuses[GroundEffectEstimate.STATUS_STALE],
            "degraded": statuses[GroundEffectEstimate.STATUS_DEGRADED],
            "false_spikes": false, "false_in_push": in_push, "cpu": cpu,
            "truth": truth, "est": est, "fg": np.array(fg), "flags": flags}


def _row(name: str, r: dict[str, Any], clean: dict[str, Any]) -> str:
    c = r["counts"]
    return (f"| {name} | {r['height_error_rms'] * 1e3:.3f} mm "
            f"({r['height_error_rms'] / clean['height_error_rms']:.2f}x) | "
            f"{r['contact_time']:.2f} s | {'yes' if r['escaped'] else 'no'} | "
            f"{r['fg_fit']:.1f} ({r['fg_fit'] - clean['fg_fit']:+.1f}) | "
            f"{r['fd_fit']:.1f} ({r['fd_fit'] - clean['fd_fit']:+.1f}) | "
            f"{c['spikes_rejected']} ({c['heights_kept']}) / {c['changes_confirmed']} / "
            f"{c['stuck_rejected']} / "
            f"{c['no_echo']} / {c['gate_forced']} | {r['stale']} | "
            f"{len(r['false_spikes'])} ({len(r['false_in_push'])}) |")


def _targets(r: dict[str, Any], clean: dict[str, Any]) -> list[tuple[str, str, bool]]:
    ratio = r["height_error_rms"] / clean["height_error_rms"]
    return [
        ("no escape, no contact beyond the clean run's",
         f"escape {'yes' if r['escaped'] else 'no'}, contact {r['contact_time']:.2f} s "
         f"against {clean['contact_time']:.2f} s",
         not r["escaped"] and r["contact_time"] <= clean["contact_time"] + 1e-9),
        ("height error RMS <= 1.3x the clean run's", f"{ratio:.2f}x", ratio <= 1.3),
        ("Fg fit within 5 points", f"{r['fg_fit']:.1f} % against {clean['fg_fit']:.1f} %",
         r["fg_fit"] >= clean["fg_fit"] - 5.0),
        ("Fd fit within 5 points", f"{r['fd_fit']:.1f} % against {clean['fd_fit']:.1f} %",
         r["fd_fit"] >= clean["fd_fit"] - 5.0),
        ("no push judged a spike", f"{len(r['false_in_push'])} samples "
         f"{[round(t, 2) for t in r['false_in_push']]}", not r["false_in_push"]),
    ]


def _bias_why(r: dict[str, Any], step: float, t_from: float) -> str:
    """The bias case's Fg error against what the plant's Fg does over the bias."""
    from evie_model.plant import Plant
    from evie_model.plant_params import PlantParams

    raw = yaml.safe_load(SCENARIO.read_text())
    plant = Plant(PlantParams(net_weight=raw["sim"]["net_weight"]))
    forces = plant.scalar_forces()
    a = r["fg"]
    t = a[:, 0] * 1e-9
    sel = (t > t_from + 1.0) & (np.abs(a[:, 5]) < 1e-9)  # settled, no push acting
    implied = np.array([forces(h + step, w, v * v)[0] - forces(h, w, v * v)[0]
                        for h, w, v in a[sel, 1:4]])
    est = dict(zip(r["est"][:, 0].astype(np.int64), r["est"][:, 1], strict=True))
    err = np.array([est[int(s)] - g for s, g in zip(a[sel, 0], a[sel, 4], strict=True)
                    if int(s) in est])
    return (f"bias {step * 1e3:.1f} mm: Fg estimate minus truth after it {err.mean():+.4f} N "
            f"mean ({np.sqrt(np.mean(err**2)):.4f} N RMS); the plant's Fg(h + "
            f"{step * 1e3:.1f} mm) - Fg(h) at the true heights {implied.mean():+.4f} N: the "
            f"estimate is the ground force of the gap the sensor reports, as it must be from "
            f"the gap alone")


def _fd_share(r: dict[str, Any], start: float, seconds: float) -> float:
    """Share of the squared drag error in [start, start + seconds)."""
    truth, est = r["truth"], r["est"]
    by = {int(s): i for i, s in enumerate(truth[:, 0])}
    rows = [(by[int(s)], fd) for s, fd in zip(est[:, 0], est[:, 2], strict=True)
            if int(s) in by]
    idx = np.array([i for i, _ in rows])
    e2 = (np.array([fd for _, fd in rows]) - truth[idx, 3]) ** 2
    t = truth[idx, 0] * 1e-9
    return float(e2[(t >= start) & (t < start + seconds)].sum() / e2.sum())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="*", default=[3, 4, 5, 6, 7, 8, 9],
                        help="other seeds for the spread of the 'all' case")
    parser.add_argument("--quick", action="store_true", help="the shipped seed only")
    args = parser.parse_args()

    clean = run({})
    gate_off = run({}, observer={"spike_gate": 0.0, "stuck_samples": 0})
    same = (np.array_equal(clean["est"], gate_off["est"])
            and np.array_equal(clean["truth"], gate_off["truth"]))
    print(f"fault-free run, gate on against gate off: estimates and truth "
          f"{'identical to the bit' if same else 'DIFFERENT'}; CPU {clean['cpu']:.2f} s "
          f"against {gate_off['cpu']:.2f} s ({clean['cpu'] / gate_off['cpu']:.2f}x, the "
          f"same process)")
    blind = run({}, known=False)
    blind_off = run({}, known=False, observer={"spike_gate": 0.0, "stuck_samples": 0})
    print(f"fault-free run, the force unknown to the observer: gate on Fg / Fd "
          f"{blind['fg_fit']:.1f} / {blind['fd_fit']:.1f} %, off {blind_off['fg_fit']:.1f} / "
          f"{blind_off['fd_fit']:.1f} %; gate verdicts {blind['counts']}")
    print()
    print("| case (shipped seed) | height error RMS | contact | escape | Fg fit [%] | "
          "Fd fit [%] | spikes (heights kept) / confirmed / stuck / no echo / forced | STALE | "
          "false "
          "spikes (in a push) |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(_row("fault-free", clean, clean))
    results = {}
    for name, faults in CASES.items():
        results[name] = run(faults)
        print(_row(name, results[name], clean))
    print()
    print("| target (all faults) | measured | |")
    print("|---|---|---|")
    for target, measured, ok in _targets(results["all"], clean):
        print(f"| {target} | {measured} | {'PASS' if ok else 'MISS'} |")
    print()
    print("Why, measured:")
    print("- " + _bias_why(results["bias"], 3e-4, 4.15))
    rest = run(ALL_BUT_BIAS)
    ratio = rest["height_error_rms"] / clean["height_error_rms"]
    print(f"- all but the bias step: height {ratio:.2f}x, Fg {rest['fg_fit']:.1f} % "
          f"({rest['fg_fit'] - clean['fg_fit']:+.1f}), Fd "
          f"{rest['fd_fit']:.1f} % ({rest['fd_fit'] - clean['fd_fit']:+.1f}), "
          f"{len(rest['false_in_push'])} push samples judged spikes")
    for name in ("spikes", "all"):
        o = run(CASES[name], oracle=True)
        print(f"- {name} with an oracle gate (knows from /evie/truth which samples carry a "
              f"spike): Fg {o['fg_fit']:.1f} %, Fd {o['fd_fit']:.1f} % "
              f"({o['fd_fit'] - clean['fd_fit']:+.1f}), height {o['height_error_rms'] * 1e3:.3f}"
              f" mm; the gate: Fd {results[name]['fd_fit']:.1f} %")
    for name, r in (("fault-free", clean), ("spikes", results["spikes"])):
        print(f"- {name}: {100 * _fd_share(r, 4.0, 0.6):.0f} % of the squared drag error in "
              f"the 0.6 s of the 5 N push into the surface")
    if args.quick:
        return 0
    print()
    print("| seed | known force | clean Fg / Fd [%] | all: Fg / Fd [%] | all but the bias: "
          "Fg / Fd [%] | height RMS ratio, all | contact clean / all [s] | escape | push "
          "samples judged spikes (all, all but the bias) |")
    print("|---|---|---|---|---|---|---|---|---|")
    spread = []
    for seed, known in [(None, True), *((s, True) for s in args.seeds), (None, False)]:
        if seed is None and known:
            c, r = clean, results["all"]
        else:
            c, r = run({}, seed, known), run(CASES["all"], seed, known)
        rest = run(ALL_BUT_BIAS, seed, known)
        if known:
            spread.append((r["fd_fit"] - c["fd_fit"], rest["fd_fit"] - c["fd_fit"],
                           rest["fg_fit"] - c["fg_fit"]))
        print(f"| {'2 (shipped)' if seed is None else seed} | {'yes' if known else 'no'} "
              f"| {c['fg_fit']:.1f} / {c['fd_fit']:.1f} | {r['fg_fit']:.1f} / "
              f"{r['fd_fit']:.1f} | {rest['fg_fit']:.1f} / {rest['fd_fit']:.1f} | "
              f"{r['height_error_rms'] / c['height_error_rms']:.2f}x | "
              f"{c['contact_time']:.2f} / {r['contact_time']:.2f} | "
              f"{'yes' if r['escaped'] or rest['escaped'] else 'no'} | "
              f"{len(r['false_in_push'])}, {len(rest['false_in_push'])} |")
    d = np.array(spread)
    print()
    print(f"Fd fit lost over the {len(d)} seeds with the force known: all faults median "
          f"{np.median(d[:, 0]):+.1f} points (worst {d[:, 0].min():+.1f}); all but the bias "
          f"median {np.median(d[:, 1]):+.1f} (worst {d[:, 1].min():+.1f}), its Fg median "
          f"{np.median(d[:, 2]):+.1f} (worst {d[:, 2].min():+.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
