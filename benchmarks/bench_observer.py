"""Benchmark of the observers: per-tick core cost and the node's CPU share, lifted and
dictionary form.

1. Core cost per tick [us], best of several repeats of many ticks: ``update`` of the lifted
   observer and of the dictionary observer (the filter arithmetic, with the dictionary's
   evaluation), one full runtime period of each (``add_pump_voltage`` +
   ``add_measurement`` + ``poll``: what the node's callbacks call), and the physics EKF
   baseline's update for comparison. The runtime period of each form is timed again with
   the estimates' bands and the online model check taken out (a stand-in that does
   nothing), in the same run: what they add (target: at most 20 %, PASS/MISS). Timings on
   a shared machine move by tens of per cent from run to run, so the verdict is taken on
   instructions, counted by valgrind's callgrind (the same count whatever else runs):
   each variant's period is run twice under it, for N and 3N ticks, and the difference
   divided by 2N is one tick's count.
2. Node CPU share: ``observer_node`` runs as its own process (``python -m
   evie_estimator.observer_node``, its EventsExecutor) on a model with dt = 10 ms and one with
   dt = 1 ms, of each form; this process feeds /evie/state and /evie/pump_cmd at the same
   rate (wall clock) and counts the estimates that come back. The share is the node
   process's utime + stime over a measurement window divided by the window (1.0 = one full
   core); the ratio dictionary / lifted of the same rate is printed (the target: within 1.3).

The lifted models are synthetic (random stable lifted models of the right shapes): the cost
of a tick does not depend on the values. The dictionary model is identified (EDMDc, the
default dictionary of 35 states) from 60 s of the simulator core's excitation at 10 ms and
given the other dt for the 1 kHz run (its values do not change the cost either).
Run: python benchmarks/bench_observer.py [--window S] [--skip-node]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from evie_estimator.observers.lifted_observer import LiftedObserver
from evie_estimator.observers.runtime import ObserverRuntime, RuntimeConfig
from evie_model.lifted import lift
from evie_model.model_file import save_model
from evie_msgs.msg import GroundEffectEstimate, PumpCommand, VerticalState
from evie_ros_common.processes import stop_process

KT = 2.43e-3
QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def synthetic_model(dt: float):
    rng = np.random.default_rng(1)
    V = rng.normal(size=(4, 4))
    A = V @ np.diag([0.98, 0.93, 0.85, 0.6]) @ np.linalg.inv(V)
    T = np.diag([1e-3, 1e-2, 0.1, 0.1])
    G = 0.03 * rng.normal(size=(4, 4))
    return lift(
        A, 0.3 * rng.normal(size=(4, 2)), T @ (rng.normal(size=(4, 4)) + 2 * np.eye(4)),
        T @ (0.5 * rng.normal(size=(4, 2))), dt=dt, u0=np.array([KT * 144.0, 0.0]),
        y0=np.array([2e-3, 0.0, 0.2, 0.0]), Q=G @ G.T + 1e-4 * np.eye(4),
        R=T @ np.diag([1e-6, 1e-6, 1e-3, 1e-3]) @ T, S=np.zeros((4, 4)),
        source={"thrust_coefficient": KT, "note": "synthetic benchmark model"},
    )


def _best_us(fn, n: int, repeats: int = 5) -> float:
    """Least CPU time of this process per call [us] over ``repeats`` runs of ``n`` calls (CPU
    time, not wall time: on a shared machine the wall clock also counts the other loads)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        fn(n)
        best = min(best, (time.process_time() - t0) / n)
    return best * 1e6


def dictionary_model(dt: float):
    """A dictionary-lifted model of the simulator's plant (60 s of excitation at 10 ms)."""
    from evaluation import identification_data

    from evie_estimator.identification.dictionary_fit import identify_dictionary
    from evie_estimator.identification.records import Record
    from evie_model.plant_params import PlantParams

    u, y = identification_data(PlantParams(net_weight=0.315), 0.01, 60.0,
                               np.random.default_rng(3))
    t = np.arange(len(u)) * 0.01
    rec = Record(t, u, y, "bench", np.sqrt(u[:, 0] / KT))
    model = identify_dictionary([rec], dt=0.01, source={"thrust_coefficient": KT})
    return model.with_(dt=dt)


class _NoTrust:
    """The runtime's EstimateTrust taken out (the reference of what it costs)."""

    def __init__(self) -> None:
        from evie_estimator.observers.model_check import CheckConfig, ModelCheck

        self.std = np.full(4, np.nan)
        self.check = ModelCheck(CheckConfig(false_alarm_rate=0.0), 0.01)

    def on_update(self, *args) -> bool:
        return False

    def predicted_std(self, steps: int) -> np.ndarray:
        return self.std

    def restart(self) -> None:
        pass


def _runtime_period(make, ym: np.ndarray, trust: bool = True):
    rt = ObserverRuntime(make(), RuntimeConfig(height_range=(-1, 1)))
    if not trust:
        rt.trust = _NoTrust()
    n = len(ym)
    state = {"k": 0}

    def period(m: int) -> None:
        k0 = state["k"]
        for k in range(k0, k0 + m):
            t = (k + 1) * 10_000_000
            rt.add_pump_voltage(t - 5_000_000, 12.0, t)
            rt.add_measurement(t, ym[k % n, 0], ym[k % n, 1], t, t)
            rt.poll(t, t)
        state["k"] = k0 + m
    return period


def _period_maker(form: str, trust: bool, n: int):
    """One runtime period of ``form`` (with or without the bands and check), for n ticks."""
    from evie_estimator.observers.dictionary_observer import DictionaryObserver

    rng = np.random.default_rng(0)
    ym = 2.5e-3 + rng.normal(size=(n, 2)) * [5e-5, 2e-3]
    ym[:, 1] -= 2.5e-3
    if form == "lifted":
        model = synthetic_model(0.01)
        return _runtime_period(lambda: LiftedObserver(model), ym, trust=trust)
    dmodel = dictionary_model(0.01)
    return _runtime_period(lambda: DictionaryObserver(dmodel), ym, trust=trust)


def _count_instructions(form: str, trust: bool, ticks: int) -> int:
    """Instructions callgrind counts for this script's ``--ticks`` run of one variant."""
    import re

    # the whole process is counted (callgrind's toggles name C functions, not Python's):
    # the start-up is the same for every tick count, so it cancels in the difference
    cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable,
           __file__, "--ticks", form, "on" if trust else "off", str(ticks)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=3600,
                         env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    found = re.search(r"Collected\s*:\s*(\d+)", out.stderr)
    if not found:
        raise RuntimeError(f"callgrind gave no count: {out.stderr[-300:]}")
    return int(found.group(1))


#: Ticks of the shorter callgrind run (the longer has 3x): about a minute each under valgrind.
TICKS = 300


def instructions_per_tick(form: str, trust: bool, n: int = TICKS) -> float:
    """One runtime tick's instructions (the difference of an n- and a 3n-tick run)."""
    return (_count_instructions(form, trust, 3 * n)
            - _count_instructions(form, trust, n)) / (2.0 * n)


def core_costs(n: int = 20000) -> dict[str, float]:
    from evie_estimator.observers.dictionary_observer import DictionaryObserver

    model = synthetic_model(0.01)
    dmodel = dictionary_model(0.01)
    rng = np.random.default_rng(0)
    ym = 2.5e-3 + rng.normal(size=(n, 2)) * [5e-5, 2e-3]
    ym[:, 1] -= 2.5e-3
    u = np.array([KT * 144.0, 0.0])

    def filt(obs):
        def run(m: int) -> None:
            for k in range(m):
                obs.update(ym[k], u)
        return run

    from evie_estimator.observers.ekf import PhysicsEKF
    from evie_model.plant import Plant
    from evie_model.plant_params import PlantParams

    ekf = PhysicsEKF(Plant(PlantParams()), 0.01)
    ekf.reset((1.46e-3, 0.0))
    ye = np.column_stack([1.46e-3 + 5e-5 * rng.normal(size=n), 2e-3 * rng.normal(size=n)])

    def ekf_step(m: int) -> None:
        for k in range(m):
            ekf.update(ye[k], (12.0, 0.0))

    return {
        "LiftedObserver.update": _best_us(filt(LiftedObserver(model)), n),
        "DictionaryObserver.update": _best_us(filt(DictionaryObserver(dmodel)), n),
        "runtime period, lifted (2 inputs + poll)": _best_us(
            _runtime_period(lambda: LiftedObserver(model), ym), n),
        "runtime period, lifted, no bands/check": _best_us(
            _runtime_period(lambda: LiftedObserver(model), ym, trust=False), n),
        "runtime period, dictionary": _best_us(
            _runtime_period(lambda: DictionaryObserver(dmodel), ym), n),
        "runtime period, dictionary, no bands/check": _best_us(
            _runtime_period(lambda: DictionaryObserver(dmodel), ym, trust=False), n),
        "PhysicsEKF.update (baseline)": _best_us(ekf_step, n // 10),
    }


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Feeder(Node):
    def __init__(self, rate_hz: float, **kw) -> None:
        super().__init__("observer_bench_feeder", **kw)
        self.state_pub = self.create_publisher(VerticalState, "/evie/state", QOS)
        self.pump_pub = self.create_publisher(PumpCommand, "/evie/pump_cmd", QOS)
        self.received = self.sent = 0
        self.create_subscription(GroundEffectEstimate, "/evie/estimate", self._on_est, QOS)
        self.rng = np.random.default_rng(0)
        self.create_timer(1.0 / rate_hz, self._on_timer)

    def _on_est(self, msg: GroundEffectEstimate) -> None:
        self.received += 1

    def _on_timer(self) -> None:
        stamp = self.get_clock().now().to_msg()
        cmd = PumpCommand(voltage=12.0)
        cmd.header.stamp = stamp
        self.pump_pub.publish(cmd)
        msg = VerticalState(height=2e-3 + 5e-5 * self.rng.standard_normal(),
                            velocity=2e-3 * self.rng.standard_normal())
        msg.header.stamp = stamp
        self.state_pub.publish(msg)
        self.sent += 1


def node_share(rate_hz: float, window: float, workdir: Path, form: str = "lifted"
               ) -> dict[str, float]:
    path = workdir / f"model_{form}_{int(rate_hz)}hz.yaml"
    model = (synthetic_model if form == "lifted" else dictionary_model)(1.0 / rate_hz)
    save_model(model, path)
    domain = str(90 + int(rate_hz) % 7)
    env = {**os.environ, "ROS_DOMAIN_ID": domain, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    # The feeder stamps with wall time, so sensor_timeout is in wall seconds here.
    log = open(workdir / f"node_{int(rate_hz)}hz.log", "w")  # noqa: SIM115 - closed below
    child = subprocess.Popen(
        [sys.executable, "-m", "evie_estimator.observer_node", "--ros-args",
         "-p", f"model_file:={path}", "-p", "height_min:=-1.0", "-p", "height_max:=1.0",
         "--log-level", "warn"],
        env=env, stdout=subprocess.DEVNULL, stderr=log)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(domain))
    feeder = Feeder(rate_hz, context=context)
    ex = EventsExecutor(context=context)
    ex.add_node(feeder)
    try:
        deadline = time.monotonic() + 30.0
        while feeder.received < 50 and time.monotonic() < deadline:  # start and warm up
            ex.spin_once(timeout_sec=0.05)
        if feeder.received < 50:
            raise RuntimeError(f"observer node did not answer (log: {log.name})")
        c0, n0, s0, t0 = _cpu_seconds(child.pid), feeder.received, feeder.sent, time.monotonic()
        while time.monotonic() - t0 < window:
            ex.spin_once(timeout_sec=0.01)
        c1, n1, s1, t1 = _cpu_seconds(child.pid), feeder.received, feeder.sent, time.monotonic()
    finally:
        ex.shutdown()
        feeder.destroy_node()
        rclpy.try_shutdown(context=context)
        stop_process(child)
        log.close()
    return {"cpu_share": (c1 - c0) / (t1 - t0), "estimate_rate": (n1 - n0) / (t1 - t0),
            "state_rate": (s1 - s0) / (t1 - t0)}


def main() -> int:
    if len(sys.argv) == 5 and sys.argv[1] == "--ticks":  # one variant, under callgrind
        form, trust, ticks = sys.argv[2], sys.argv[3] == "on", int(sys.argv[4])
        period = _period_maker(form, trust, 4 * ticks)
        period(200)  # warm: imports, first designs
        period(ticks)
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=10.0, help="[s] CPU measurement window")
    ap.add_argument("--skip-node", action="store_true", help="core costs only")
    ap.add_argument("--skip-instructions", action="store_true",
                    help="no callgrind count of the bands' and check's cost")
    args = ap.parse_args()
    print("core cost per tick (best of 5):")
    costs = core_costs()
    for name, us in costs.items():
        print(f"  {name:44s} {us:8.1f} us")
    for form in ("lifted", "dictionary"):
        key = "runtime period, lifted (2 inputs + poll)" if form == "lifted" else \
            "runtime period, dictionary"
        ratio = costs[key] / costs[f"runtime period, {form}, no bands/check"]
        print(f"  bands and model check, {form} form: x{ratio:.2f} the runtime period without "
              f"them (CPU time, load {os.getloadavg()[0]:.1f})")
    if not args.skip_instructions:
        print("instructions per runtime tick (callgrind; the verdict):")
        for form in ("lifted", "dictionary"):
            on = instructions_per_tick(form, True, TICKS)
            off = instructions_per_tick(form, False, TICKS)
            ratio = on / off
            print(f"  {form:10s}: {on:9.0f} with the bands and check, {off:9.0f} without: "
                  f"x{ratio:.3f}: {'PASS' if ratio <= 1.2 else 'MISS'} (<= 1.2)")
    if args.skip_node:
        return 0
    print(f"node CPU share (observer_node process, {args.window:.0f} s window; 1.0 = one core):")
    with tempfile.TemporaryDirectory() as d:
        for rate in (100.0, 1000.0):
            share = {}
            for form in ("lifted", "dictionary"):
                r = node_share(rate, args.window, Path(d), form)
                share[form] = r["cpu_share"]
                print(f"  {rate:6.0f} Hz, {form:10s}: CPU {100 * r['cpu_share']:5.1f} % of a "
                      f"core; samples fed {r['state_rate']:7.1f} /s, estimates back "
                      f"{r['estimate_rate']:7.1f} /s")
            print(f"  {rate:6.0f} Hz: dictionary / lifted CPU "
                  f"{share['dictionary'] / share['lifted']:.2f}")
    print(f"  (machine: {os.cpu_count()} cores, shared; wall-clock timers)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
