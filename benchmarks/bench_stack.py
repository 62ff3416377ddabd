"""Benchmark of the EVIE stack: rate, lost messages, sample-to-command latency, CPU, lockstep RTF.

What runs (each on a fresh ROS_DOMAIN_ID, reserve_domain's, discovery on this host):

1. The stack (``evie_bringup.runners.stack.run``: sim, observer, controller, recorder to MCAP,
   director) in realtime mode at 100 Hz and at 1 kHz, in one process (every node in one
   EventsExecutor) and as one process per node, for ``--seconds`` of measurement each. The
   models are identified here, before the runs, from offline simulator data of the stack's
   plant (``evaluation.identify_from_plant``: the excitation scenario's kind of random
   voltage steps, dither and pushes -> N4SID order 4 -> lift), once at
   dt = 0.01 s and once at dt = 0.001 s (identified at that dt, not resampled); their
   ``source`` records k_thrust, input_delay = 1 and the identified height range, as the
   identification does. The closed loop holds 3 mm at W_net = 0.315 N.
2. Right after each stack run, the reference: a bare relay chain of three rclpy nodes passing
   the same message types (so the same sizes: VerticalState -> GroundEffectEstimate ->
   PumpCommand) with the same QoS, at the same rate, in one process (one EventsExecutor) or
   in three (an EventsExecutor each); see benchmarks/stack_probe.py.
3. The stack in lockstep mode at 100 Hz, in one process and in several: the real-time factor.
4. The floor of a lockstep step (stack_probe.py ring): the bare relay closed into a ring, and
   the stack's whole graph (its topics, subscriptions, sim-time clocks, recorder and director)
   with callbacks that do nothing, in one process, each for as many steps as the lockstep
   runs; the stack's step against both says how much of it is the graph and how much the
   stack's own work.

How it is measured: a probe process (benchmarks/stack_probe.py) subscribes to /evie/state,
/evie/estimate and /evie/pump_cmd and records each message's header stamp and the system
clock at reception. A pump command carries the stamp of the estimate it was computed from,
which carries the stamp of its state sample, so latency = reception of pump command with
stamp s minus reception of state sample s (median, p99). The window opens ``--warmup`` s (of
stamps) after the loop closed (first estimate and first pump command seen) and lasts
``--seconds`` (ending 1 s before the run's end at the latest); lockstep runs simulate
10 x ``--seconds``, so that their window is about ``--seconds`` of wall time at the target.

- Achieved rate: sim steps advanced per wall second over the window (the realtime sim steps
  once per timer tick, so late ticks show as a lower rate); lockstep real-time factor: sim
  seconds per wall second over the window.
- Lost per topic: the window's sim steps (the step counter: one /clock, /evie/truth and
  /evie/state per step, one estimate and one command per state sample) minus the distinct
  stamps of that topic recorded in the run's bag. The probe's own losses and the node
  counters in the bag's /diagnostics (sim: steps, commands received; observer: states
  received, estimates published; controller: estimates received, commands sent, between
  each node's first and last diagnostics in the window) are printed as a cross-check: they
  tell a message lost in transport from a period in which none was published.
- CPU: utime + stime from /proc over the window, per process (per node across processes; in
  one process the whole stack process, and its executor thread apart from the DDS threads),
  in % of one core.

Targets, each printed with PASS or MISS against the relay chain of the same run:
lockstep per-step wall cost <= 2x the relay's loop (its median state-to-command latency, in
one process and across processes); realtime 1 kHz in one process achieved with 0 lost; realtime
100 Hz latency median <= 1.5x the relay's; at 100 Hz across processes each node's CPU <= 2x a
relay node's (the mean of its three).

The models are of the form ``identify`` ships by default (``--form dictionary``), or the
lifted N4SID form (``--form feedthrough``).

Run: python benchmarks/bench_stack.py [--seconds 60] [--form dictionary] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evie_ros_common.processes import reserve_domain

HERE = Path(__file__).resolve().parent
PROBE = HERE / "stack_probe.py"
W_NET = 0.315          # [N] the stack scenarios' net weight (beta = 0.9 at 12 V)
SETPOINT = 3.0e-3      # [m]
STARTUP_SLACK = {"single": 0.5, "multi": 15.0}  # [s] sim time for start-up before the window
TOPICS = ("/evie/state", "/evie/estimate", "/evie/pump_cmd", "/evie/truth", "/clock")
SHORT = {"/evie/state": "st", "/evie/estimate": "est", "/evie/pump_cmd": "cmd",
         "/evie/truth": "tru", "/clock": "clk"}
LATENCY_RATIO = 1.5  # realtime 100 Hz latency median against the relay's
STEP_RATIO = 2.0  # lockstep per-step wall cost against the relay's loop
CPU_RATIO = 2.0  # a node's CPU at 100 Hz against a relay node's
LOCKSTEP_SIM_PER_SECOND = 10.0  # lockstep runs simulate this many s per --seconds
_STAMP = struct.Struct("<iI")


# ------------------------------------------------------------------------------ models
def build_models(workdir: Path, form: str) -> dict[float, Path]:
    """Identify the 100 Hz and 1 kHz models from offline simulator data; returns paths."""
    from evaluation import identify_from_plant

    from evie_model.model_file import save_model
    from evie_model.plant_params import PlantParams

    params = PlantParams(net_weight=W_NET)
    paths = {}
    for rate in (100.0, 1000.0):
        t0 = time.perf_counter()
        model = identify_from_plant(params, dt=1.0 / rate, duration=60.0, seed=1,
                                    form=form)
        paths[rate] = save_model(model, workdir / f"model_{int(rate)}hz.yaml")
        lo, hi = model.source["operating_region"]["height"]
        print(f"model dt = {model.dt:g} s: identified from {model.source['samples']} samples "
              f"in {time.perf_counter() - t0:.1f} s, height range [{lo * 1e3:.2f}, "
              f"{hi * 1e3:.2f}] mm, |eig(Al)| max {np.abs(np.linalg.eigvals(model.Al)).max():.5f}"
              f" -> {paths[rate]}")
    return paths


# ------------------------------------------------------------------------------ runs
@dataclass
class Measured:
    """What one run (stack or relay) gave."""

    label: str
    rate: float
    achieved: float = math.nan          # [steps / wall s]
    window: float = math.nan            # [s] wall
    lost: dict[str, int] = field(default_factory=dict)        # bag (stack) or probe
    probe_lost: dict[str, int] = field(default_factory=dict)
    latency: np.ndarray = field(default_factory=lambda: np.empty(0))  # [s]
    cpu: dict[str, float] = field(default_factory=dict)       # label -> % of one core
    threads: dict[str, float] = field(default_factory=dict)
    hops: dict[str, float] = field(default_factory=dict)   # [s] median per hop
    max_gap: int = 0                    # longest run of periods without an estimate
    load: tuple[float, float] = (math.nan, math.nan)
    counters: list[str] = field(default_factory=list)
    note: str = ""

    def lat(self, q: float) -> float:
        return float(np.percentile(self.latency, q)) if self.latency.size else math.nan


def _env(domain: int) -> dict[str, str]:
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")


class Probe:
    """The probe process (see stack_probe.py) for one run."""

    def __init__(self, domain: int, out: Path, duration: float, seconds: float,
                 warmup: float) -> None:
        self.out = out
        self.proc = subprocess.Popen(
            [sys.executable, str(PROBE), "probe", "--out", str(out), "--root-pid",
             str(os.getpid()), "--duration", str(duration), "--seconds", str(seconds),
             "--warmup", str(warmup)],
            env=_env(domain), stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()  # "ready" once subscribed
        if line.strip() != "ready":
            self.proc.kill()
            raise RuntimeError(f"probe did not start (exit {self.proc.wait()})")

    def stop(self) -> dict[str, Any]:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=30)
        with np.load(self.out) as z:
            data = {k: z[k] for k in ("state", "estimate", "pump_cmd")}
            data["meta"] = json.loads(str(z["meta"]))
        return data


def _first_receptions(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct stamps [ns] (sorted) and the first reception time [ns] of each."""
    if a.size == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    stamps, idx = np.unique(a[:, 0], return_index=True)
    return stamps, a[idx, 1]


def _steps(stamps: np.ndarray, dt_ns: int) -> np.ndarray:
    return np.rint(stamps / dt_ns).astype(np.int64)


def analyse_probe(m: Measured, data: dict[str, Any], rate: float) -> tuple[int, int]:
    """Rate, probe losses, latency and CPU from the probe's data; returns the window (steps)."""
    meta = data["meta"]
    if meta["start_stamp"] is None:
        m.note = "no measurement window (no estimate or no command, or too short a run)"
        return 0, -1
    dt_ns = round(1e9 / rate)
    k0, k1 = round(meta["start_stamp"] / dt_ns), round(meta["end_stamp"] / dt_ns)
    expected = k1 - k0 + 1
    rx = {}
    for topic, key in (("/evie/state", "state"), ("/evie/estimate", "estimate"),
                       ("/evie/pump_cmd", "pump_cmd")):
        stamps, t = _first_receptions(data[key])
        k = _steps(stamps, dt_ns)
        on_grid = np.abs(stamps - k * dt_ns) < dt_ns // 100
        keep = on_grid & (k >= k0) & (k <= k1)
        rx[key] = (k[keep], t[keep])
        m.probe_lost[topic] = int(expected - np.count_nonzero(keep))
    ks, ts = rx["state"]
    if ks.size >= 2:
        m.achieved = (ks[-1] - ks[0]) / ((ts[-1] - ts[0]) * 1e-9)
        m.window = (ts[-1] - ts[0]) * 1e-9
    kc, tc = rx["pump_cmd"]
    both, i_s, i_c = np.intersect1d(ks, kc, assume_unique=True, return_indices=True)
    inner = (both != k0) & (both != k1)  # the /proc reads sat at the window's two ends
    m.latency = (tc[i_c][inner] - ts[i_s][inner]) * 1e-9
    ke, te = rx["estimate"]
    for name, (ka, ta), (kb, tb) in (("state->estimate", (ks, ts), (ke, te)),
                                     ("estimate->command", (ke, te), (kc, tc))):
        both, ia, ib = np.intersect1d(ka, kb, assume_unique=True, return_indices=True)
        inner = (both != k0) & (both != k1)
        if np.any(inner):
            m.hops[name] = float(np.median(tb[ib][inner] - ta[ia][inner])) * 1e-9
    if ke.size >= 2:
        gaps = np.diff(np.concatenate([[k0], ke, [k1]]))
        m.max_gap = int(gaps.max()) - 1
        if m.max_gap * (1.0 / rate) > 1.0:
            m.note = (f"OBSERVER STALLED: {m.max_gap} periods in a row without an estimate "
                      "(the loop ran on the controller's watchdog meanwhile)")
    else:
        m.note = "OBSERVER STALLED: no estimates in the window"
    snaps = meta["snapshots"]
    if len(snaps) == 2:
        a, b = snaps
        wall = b["t"] - a["t"]
        tck = meta["clk_tck"]
        for pid, pb in b["procs"].items():
            pa = a["procs"].get(pid)
            if pa is None:
                continue
            name = _proc_label(pb["cmdline"])
            m.cpu[name] = m.cpu.get(name, 0.0) + 100.0 * (pb["ticks"] - pa["ticks"]) / tck / wall
            if name.startswith("stack"):
                for tid, (comm, ticks) in pb["tasks"].items():
                    if tid in pa["tasks"]:
                        group = ("executor (main) thread" if tid == pid else
                                 "dds threads" if comm.startswith("dds.") else "other threads")
                        d = 100.0 * (ticks - pa["tasks"][tid][1]) / tck / wall
                        m.threads[group] = m.threads.get(group, 0.0) + d
    return k0, k1


def _proc_label(cmdline: str) -> str:
    for key, name in (("sim_node", "sim"), ("observer_node", "observer"),
                      ("controller_node", "controller"), ("--role all", "relay (3 nodes)"),
                      ("--role source", "source"), ("--role estimate", "hop 1"),
                      ("--role command", "hop 2")):
        if key in cmdline:
            return name
    if "bench_stack.py" in cmdline:
        return "stack"
    return cmdline[:40] or "?"


def analyse_bag(m: Measured, bag: Path, rate: float, k0: int, k1: int) -> None:
    """Losses per topic against the step counter, and the nodes' own counters."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message

    from evie_bag import BagReader

    dt_ns = round(1e9 / rate)
    stamps: dict[str, list[int]] = {t: [] for t in TOPICS}
    diags: list[tuple[int, str, dict[str, str]]] = []
    with BagReader(bag) as reader:
        for msg in reader.messages([*TOPICS, "/diagnostics"]):
            sec, nsec = _STAMP.unpack_from(msg.data, 4)
            s = sec * 1_000_000_000 + nsec
            if msg.topic == "/diagnostics":
                arr = deserialize_message(msg.data, DiagnosticArray)
                for st in arr.status:
                    diags.append((s, st.name, {kv.key: kv.value for kv in st.values}))
            else:
                stamps[msg.topic].append(s)
    expected = k1 - k0 + 1
    for topic, values in stamps.items():
        k = np.unique(_steps(np.asarray(values, dtype=np.int64), dt_ns)) if values else []
        m.lost[topic] = int(expected - np.count_nonzero((np.asarray(k) >= k0)
                                                        & (np.asarray(k) <= k1)))
    # node counters between their first and last diagnostics inside the window
    checks = (("evie_sim: plant", ("steps", "commands_received")),
              ("evie_observer: estimator", ("state_received", "published")),
              ("evie_controller: control", ("estimates", "commands")))
    lo, hi = k0 * dt_ns, k1 * dt_ns
    for name, keys in checks:
        inside = [(s, v) for s, n, v in diags if n == name and lo <= s <= hi]
        if len(inside) < 2:
            continue
        (s0, v0), (s1, v1) = inside[0], inside[-1]
        span = round((s1 - s0) / dt_ns)
        parts = [f"{key} {int(v1[key]) - int(v0[key])}" for key in keys if key in v0]
        m.counters.append(f"{name.split(':')[0]}: {span} steps between its diagnostics, "
                          + ", ".join(parts))


def _scenario(rate: float, process: str, mode: str, duration: float, model: Path,
              controller_mode: str = "lqr") -> Any:
    from evie_bringup.runners.scenario import Scenario, SetpointChange

    return Scenario(name=f"bench_{mode}_{int(rate)}hz_{process}_{controller_mode}",
                    duration=duration, mode=mode, rate_hz=rate, process=process, seed=1,
                    model_file=str(model), controller_mode=controller_mode,
                    setpoints=(SetpointChange(0.0, SETPOINT),),
                    sim={"net_weight": W_NET, "initial_height": SETPOINT})


def measure_stack(rate: float, process: str, mode: str, seconds: float, warmup: float,
                  model: Path, workdir: Path, controller_mode: str = "lqr") -> Measured:
    """One stack run with the probe (the controller in ``controller_mode``); bag in
    ``workdir``."""
    from evie_bringup.runners.stack import run

    if mode == "realtime":
        duration = STARTUP_SLACK[process] + warmup + seconds + 1.0
        window = seconds
    else:  # lockstep: 10 x --seconds of sim time, so about --seconds of wall at the target
        duration = LOCKSTEP_SIM_PER_SECOND * seconds
        window = duration
    m = Measured(f"stack {mode} {process}", rate)
    with reserve_domain() as domain:
        load0 = os.getloadavg()[0]
        probe = Probe(domain, workdir / f"probe_{mode}_{int(rate)}_{process}.npz", duration,
                      window, warmup)
        try:
            result = run(_scenario(rate, process, mode, duration, model, controller_mode),
                         workdir,
                         process=process, domain_id=domain, progress=False)
        finally:
            data = probe.stop()
        m.load = (load0, os.getloadavg()[0])
    k0, k1 = analyse_probe(m, data, rate)
    if result.bag is not None and k1 >= k0:
        analyse_bag(m, result.bag, rate, k0, k1)
    m.note = (m.note + f" run: {result.sim_time:.1f} s sim in {result.wall_time:.1f} s wall "
              f"incl. start-up; bag {result.bag}").strip()
    return m


def measure_relay(rate: float, process: str, seconds: float, warmup: float,
                  workdir: Path, executor: str = "events") -> Measured:
    """The bare relay chain at ``rate``, in one process or three, with the probe."""
    duration = warmup + seconds + 1.5
    m = Measured(f"relay {process}" + ("" if executor == "events" else f" ({executor})"),
                 rate)
    roles = ["all"] if process == "single" else ["command", "estimate", "source"]
    with reserve_domain() as domain:
        load0 = os.getloadavg()[0]
        probe = Probe(domain, workdir / f"probe_relay_{int(rate)}_{process}.npz", duration,
                      seconds, warmup)
        procs = [subprocess.Popen([sys.executable, str(PROBE), "relay", "--role", role,
                                   "--rate", str(rate), "--seconds", str(duration),
                                   "--executor", executor],
                                  env=_env(domain)) for role in roles]
        try:
            procs[-1].wait(timeout=duration + 120.0)  # the source (or all) ends by itself
        finally:
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs:
                p.wait(timeout=30)
            data = probe.stop()
        m.load = (load0, os.getloadavg()[0])
    analyse_probe(m, data, rate)
    if "stack" in m.cpu:  # the benchmark process itself, waiting
        m.cpu["bench (idle)"] = m.cpu.pop("stack")
    m.lost = dict(m.probe_lost)
    return m


def measure_ring(graph: str, steps: int, workdir: Path) -> float:
    """Wall time per lockstep step [s] of the do-nothing ring (stack_probe.py ring) of
    ``graph`` in one process, with the probe attached as in the stack's runs."""
    with reserve_domain() as domain:
        probe = Probe(domain, workdir / f"probe_ring_{graph}.npz", steps * 0.01, steps * 0.01,
                      0.0)
        try:
            res = subprocess.run([sys.executable, str(PROBE), "ring", "--graph", graph,
                                  "--steps", str(steps), "--readers", "1"],
                                 env=_env(domain), capture_output=True, text=True,
                                 timeout=600, check=True)
        finally:
            probe.stop()
    return float(json.loads(res.stdout.strip().splitlines()[-1])["per_step_s"])


# ------------------------------------------------------------------------------ report
def _ms(x: float) -> str:
    return "-" if math.isnan(x) else f"{x * 1e3:.2f}"


def _lost(d: dict[str, int], topics: tuple[str, ...]) -> str:
    return "/".join(str(d.get(t, "-")) for t in topics) if d else "-"


def _cpu(m: Measured) -> str:
    if not m.cpu:
        return "-"
    if "stack" in m.cpu and len(m.cpu) == 1:
        ex = m.threads.get("executor (main) thread", math.nan)
        return f"{m.cpu['stack']:.0f} (exec thr {ex:.0f})"
    order = ("sim", "observer", "controller", "stack", "relay (3 nodes)", "source", "hop 1",
             "hop 2")
    short = {"sim": "sim", "observer": "obs", "controller": "ctl", "stack": "rec+dir",
             "relay (3 nodes)": "all", "source": "src", "hop 1": "h1", "hop 2": "h2"}
    parts = [f"{short[k]} {m.cpu[k]:.0f}" for k in order if k in m.cpu
             and not (k == "stack" and m.label.startswith("relay"))]
    return " ".join(parts)


def _verdicts(m: Measured, ref: Measured | None,
              relays: dict[tuple[float, str], Measured]) -> list[str]:
    """This row's targets (the module's docstring): ``ref`` is the relay of the same
    configuration, ``relays`` every relay of the run (the lockstep rows compare with the
    100 Hz ones)."""
    out = ["OBSERVER STALLED"] if "STALLED" in m.note else []
    process = "multi" if m.label.endswith("multi") else "single"
    if m.label.startswith("stack realtime") and m.rate == 1000.0 and process == "single":
        total = sum(m.lost.values())  # the bag against the step counter
        ok = total == 0 and m.achieved >= 0.99 * m.rate
        out.append(f"{m.achieved:.0f} Hz, {total} lost: {'PASS' if ok else 'MISS'}")
    if ref is not None and m.rate == 100.0:
        r50 = m.lat(50) / ref.lat(50)
        out.append(f"lat x{r50:.2f}: {'PASS' if r50 <= LATENCY_RATIO else 'MISS'}")
    if ref is not None and m.rate == 100.0 and process == "multi":
        hops = [ref.cpu[k] for k in ("source", "hop 1", "hop 2") if k in ref.cpu]
        if hops:
            relay_node = sum(hops) / len(hops)
            worst = max((m.cpu[k] / relay_node, k) for k in ("sim", "observer", "controller")
                        if k in m.cpu)
            out.append(f"CPU x{worst[0]:.1f} ({worst[1]}): "
                       f"{'PASS' if worst[0] <= CPU_RATIO else 'MISS'}")
    loop = relays.get((100.0, process))
    if m.label.startswith("stack lockstep"):
        step_ms = 1e3 / m.achieved
        if loop is not None and loop.latency.size:
            ratio = step_ms / (loop.lat(50) * 1e3)
            out.append(f"step {step_ms:.2f} ms = x{ratio:.1f} relay loop: "
                       f"{'PASS' if ratio <= STEP_RATIO else 'MISS'}")
        else:
            out.append(f"step {step_ms:.2f} ms ({m.achieved / m.rate:.1f}x RT)")
    return out


def print_table(rows: list[tuple[Measured, Measured | None]]) -> None:
    relays = {(r.rate, "multi" if m.label.endswith("multi") else "single"): r
              for m, r in rows if r is not None}
    head = ("configuration", "target Hz", "achieved Hz", "lost st/est/cmd/tru/clk",
            "lat med/p99 ms", "CPU % core", "load1 start>end", "relay: achieved Hz",
            "lost st/est/cmd", "lat med/p99 ms", "CPU % core", "load1 start>end", "targets")
    table = []
    for m, r in rows:
        rate_text = f"{m.achieved:.1f}"
        if m.label.startswith("stack lockstep"):
            rate_text += f" ({m.achieved / m.rate:.1f}x RT)"
        row = [m.label.replace("stack ", ""), f"{m.rate:.0f}", rate_text, _lost(m.lost, TOPICS),
               f"{_ms(m.lat(50))}/{_ms(m.lat(99))}", _cpu(m),
               f"{m.load[0]:.2f}>{m.load[1]:.2f}"]
        if r is not None:
            row += [f"{r.achieved:.1f}", _lost(r.lost, TOPICS[:3]),
                    f"{_ms(r.lat(50))}/{_ms(r.lat(99))}", _cpu(r),
                    f"{r.load[0]:.2f}>{r.load[1]:.2f}"]
        else:
            row += ["-"] * 5
        row.append("; ".join(_verdicts(m, r, relays)) or "-")
        table.append(row)
    widths = [max(len(h), *(len(row[i]) for row in table)) for i, h in enumerate(head)]
    line = " | ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))
    print(line)
    print("-+-".join("-" * w for w in widths))
    for row in table:
        print(" | ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)))


def print_details(rows: list[tuple[Measured, Measured | None]]) -> None:
    for m, r in rows:
        print(f"{m.label} at {m.rate:.0f} Hz: window {m.window:.1f} s wall, "
              f"{m.latency.size} latency pairs ("
              + ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in m.hops.items())
              + f" median); longest run without an estimate {m.max_gap} periods; "
              "probe lost st/est/cmd "
              f"{_lost(m.probe_lost, TOPICS[:3])}; CPU "
              + ", ".join(f"{k} {v:.1f}" for k, v in m.cpu.items())
              + ("; threads " + ", ".join(f"{k} {v:.1f}" for k, v in m.threads.items())
                 if m.threads else "") + " [% core]")
        for c in m.counters:
            print(f"    node counters: {c}")
        if m.note:
            print(f"    {m.note}")
        if r is not None:
            print(f"  reference {r.label}: window {r.window:.1f} s, {r.latency.size} pairs ("
                  + ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in r.hops.items())
                  + " median), "
                  "CPU " + ", ".join(f"{k} {v:.1f}" for k, v in r.cpu.items()) + " [% core]"
                  + (f"; {r.note}" if r.note else ""))


def print_floors(rows: list[tuple[Measured, Measured | None]], floors: dict[str, float]
                 ) -> None:
    """The lockstep step against the do-nothing rings of this run (what the graph costs)."""
    bare, graph = floors["bare"], floors["stack"]
    print(f"lockstep floor, one process, callbacks that only pass the stamp on: bare ring "
          f"(state -> estimate -> command -> state) {bare * 1e3:.2f} ms/step; the stack's "
          f"graph (5 topics, recorder, director, 3 sim-time clocks) {graph * 1e3:.2f} ms/step "
          f"(x{graph / bare:.1f} the bare ring)")
    for m, _ in rows:
        if m.label == "stack lockstep single" and m.achieved > 0:
            step = 1.0 / m.achieved
            print(f"  stack lockstep single {step * 1e3:.2f} ms/step = x{step / graph:.2f} its "
                  f"graph's floor, x{step / bare:.1f} the bare ring; the stack's own work "
                  f"(plant, observer, controller, bag writing) {(step - graph) * 1e3:.2f} "
                  "ms/step")


def _message_sizes() -> str:
    from rclpy.serialization import serialize_message

    from evie_msgs.msg import GroundEffectEstimate, PumpCommand, VerticalState

    s = VerticalState()
    s.header.frame_id = "surface"
    sizes = [len(serialize_message(x)) for x in (s, GroundEffectEstimate(), PumpCommand())]
    return "VerticalState {} B, GroundEffectEstimate {} B, PumpCommand {} B (CDR)".format(*sizes)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0,
                    help="[s] measurement window of each realtime run; lockstep runs "
                         "simulate this long (default 60)")
    ap.add_argument("--warmup", type=float, default=2.0,
                    help="[s] skipped after the first pump command (default 2)")
    ap.add_argument("--keep", metavar="DIR", help="keep models, bags and probe data here")
    ap.add_argument("--only", nargs="*", metavar="RATE:PROCESS",
                    help="realtime configurations to run, e.g. 1000:multi (default: all); "
                         "lockstep runs unless --no-lockstep")
    ap.add_argument("--no-lockstep", action="store_true")
    ap.add_argument("--form", choices=("dictionary", "feedthrough"), default="dictionary",
                    help="the models' form (default dictionary: what identify ships)")
    ap.add_argument("--relay-executor", choices=("events", "single_threaded"),
                    default="events", help="executor of the relay chain's processes "
                    "(default events; single_threaded is what rclpy.spin uses)")
    args = ap.parse_args(argv)
    workdir = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_stack_"))
    workdir.mkdir(parents=True, exist_ok=True)
    configs = [(100.0, "single"), (100.0, "multi"), (1000.0, "single"), (1000.0, "multi")]
    if args.only is not None:
        wanted = {(float(c.split(":")[0]), c.split(":")[1]) for c in args.only}
        configs = [c for c in configs if c in wanted]
    print(f"bench_stack: {os.cpu_count()} cores (shared), load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())} at start; --seconds "
          f"{args.seconds:g}; messages: {_message_sizes()}")
    t_start = time.monotonic()
    try:
        models = build_models(workdir, args.form)
        rows: list[tuple[Measured, Measured | None]] = []
        for rate, process in configs:
            for what in ("stack", "relay"):
                print(f"[{time.monotonic() - t_start:6.0f} s] {what} realtime {rate:.0f} Hz "
                      f"{process} ...", flush=True)
                if what == "stack":
                    m = measure_stack(rate, process, "realtime", args.seconds, args.warmup,
                                      models[rate], workdir)
                else:
                    r = measure_relay(rate, process, args.seconds, args.warmup, workdir,
                                      args.relay_executor)
                    rows.append((m, r))
        if not args.no_lockstep:
            for process in ("single", "multi"):
                print(f"[{time.monotonic() - t_start:6.0f} s] stack lockstep 100 Hz {process} "
                      "...", flush=True)
                rows.append((measure_stack(100.0, process, "lockstep", args.seconds,
                                           args.warmup, models[100.0], workdir), None))
        floors: dict[str, float] = {}
        if not args.no_lockstep:
            steps = int(LOCKSTEP_SIM_PER_SECOND * args.seconds * 100.0)
            for graph in ("bare", "stack"):
                print(f"[{time.monotonic() - t_start:6.0f} s] floor: {graph} ring, {steps} "
                      "lockstep steps ...", flush=True)
                floors[graph] = measure_ring(graph, steps, workdir)
        print()
        print_table(rows)
        print()
        print_details(rows)
        if floors:
            print()
            print_floors(rows, floors)
        print(f"\nload average {' '.join(f'{x:.2f}' for x in os.getloadavg())} at end; "
              f"total {time.monotonic() - t_start:.0f} s; latency = system clock at the probe, "
              "pump command minus its state sample; CPU in % of one core over the window")
    finally:
        if args.keep:
            print(f"models, bags and probe data kept in {workdir}")
        else:
            shutil.rmtree(workdir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
