"""What an adversary, a dead node or a frozen process must not break: the real nodes, spun
in-process (or as processes where the defect was in a process), against forged stamps, floods,
dead peers and harmful parameters."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ament_index_python.packages import get_package_prefix
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from evie_msgs.msg import GroundEffectEstimate, PumpCommand, SimTruth, VerticalState
from evie_msgs.srv import ApplyForce
from evie_ros_common.node import LOOP_QOS, freeze_heap
from evie_ros_common.processes import stop_process
from evie_ros_common.stamps import stamp_ns, to_stamp

DEEP = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000,
                  reliability=ReliabilityPolicy.RELIABLE)
FUTURE_NS = 1000 * 10**9  # a stamp 1000 s ahead
H0 = 3e-3
W_NET = 0.315


class Probe(Node):
    """Records the loop and injects forged messages."""

    def __init__(self, **kwargs) -> None:
        super().__init__("reliability_probe", **kwargs)
        self.truth: list[SimTruth] = []
        self.est: list[GroundEffectEstimate] = []
        self.cmds: list[PumpCommand] = []
        self.diag: dict[str, dict[str, str]] = {}
        self.create_subscription(SimTruth, "/evie/truth", self.truth.append, DEEP)
        self.create_subscription(GroundEffectEstimate, "/evie/estimate", self.est.append, DEEP)
        self.create_subscription(PumpCommand, "/evie/pump_cmd", self.cmds.append, DEEP)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 100)
        self.state_pub = self.create_publisher(VerticalState, "/evie/state", LOOP_QOS)
        self.est_pub = self.create_publisher(GroundEffectEstimate, "/evie/estimate", LOOP_QOS)
        self.pump_pub = self.create_publisher(PumpCommand, "/evie/pump_cmd", LOOP_QOS)
        self.force = self.create_client(ApplyForce, "/evie_sim/apply_force")

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            level = int.from_bytes(st.level, "little") if isinstance(st.level, bytes) \
                else int(st.level)
            self.diag[st.name] = {"level": level, "message": st.message,
                                  **{kv.key: kv.value for kv in st.values}}

    @property
    def sim_time(self) -> float:
        return stamp_ns(self.truth[-1].header.stamp) * 1e-9 if self.truth else 0.0


class Loop:
    """Simulator, observer and controller on the shipped default model, one executor."""

    def __init__(self, context, spin_until, mode: str = "lockstep", observer=None,
                 controller=None, sim=None) -> None:
        from evie_controller.controller_node import ControllerNode
        from evie_estimator.observer_node import ObserverNode
        from evie_sim_node.sim_node import SimNode

        lockstep = mode == "lockstep"
        sim_params = {"mode": mode, "rate_hz": 100.0, "net_weight": W_NET,
                      "initial_height": H0, "seed": 3, "autostart": False,
                      "start_settle": 0.0, "lockstep_republish_period": 0.0,
                      **(sim or {})}
        common = [Parameter("use_sim_time", value=True),
                  Parameter("model_file", value="default")]
        self.probe = Probe(context=context)
        self.observer = ObserverNode(context=context, parameter_overrides=common + [
            Parameter(k, value=v) for k, v in {"input_timeout": 2.0 if lockstep else 0.02,
                                               **(observer or {})}.items()])
        self.controller = ControllerNode(context=context, parameter_overrides=common + [
            Parameter(k, value=v) for k, v in {"estimate_timeout": 2.0 if lockstep else 0.1,
                                               **(controller or {})}.items()])
        self.sim = SimNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in sim_params.items()])
        self.nodes = [self.sim, self.observer, self.controller, self.probe]
        self.executor = EventsExecutor(context=context)  # what the nodes spin on in a stack
        for n in self.nodes:
            self.executor.add_node(n)
        freeze_heap()  # what a node process does before it spins
        self.spin_until = spin_until
        assert spin_until(self.executor, lambda: self.sim.request_start().startswith(
            "starting in") or self.sim.started, 10.0)
        assert spin_until(self.executor, lambda: self.sim.started, 10.0)

    def run_until(self, t: float, timeout: float = 60.0) -> None:
        assert self.spin_until(self.executor, lambda: self.probe.sim_time >= t - 1e-9,
                               timeout), f"sim time stuck at {self.probe.sim_time:.3f} s"

    def spin(self, seconds: float) -> None:
        self.spin_until(self.executor, lambda: False, seconds)

    def remove(self, node: Node) -> None:
        self.executor.remove_node(node)
        node.destroy_node()
        self.nodes.remove(node)

    def close(self) -> None:
        self.executor.shutdown()
        for n in self.nodes:
            n.destroy_node()
        self.nodes = []  # closed once, by a test or after it


@pytest.fixture
def loop(ros_context, spin_until, closing):
    return lambda **kw: closing(Loop(ros_context, spin_until, **kw))


def _stamps(msgs) -> np.ndarray:
    return np.array([stamp_ns(m.header.stamp) for m in msgs], dtype=np.int64)


def _samples_after(lp: Loop, t: float) -> tuple[np.ndarray, np.ndarray]:
    truth = _stamps(lp.probe.truth)
    est = _stamps(lp.probe.est)
    return truth[truth > t * 1e9], est[est > t * 1e9]


#: The nodes' input rules that admit every publisher: the tests of the content checks forge
#: from the probe, which the default rule (lock onto the first valid publisher) would drop as
#: foreign before the checks see it (test_forgeries_from_another_node_are_foreign).
ANY_SOURCE = {"observer": {"state_source": "*", "pump_cmd_source": "*"},
              "controller": {"estimate_source": "*"}}


def test_a_state_stamped_in_the_future_blinds_nothing(loop):
    lp = loop(**ANY_SOURCE)
    lp.run_until(0.5)
    forged = VerticalState(height=H0, velocity=0.0)
    forged.header.stamp = to_stamp(round(lp.probe.sim_time * 1e9) + FUTURE_NS)
    lp.probe.state_pub.publish(forged)
    lp.run_until(2.0)
    truth, est = _samples_after(lp, 0.6)
    np.testing.assert_array_equal(est[: len(truth)], truth[: len(est)])
    assert len(est) >= len(truth) - 1  # every later sample estimated (the last in flight)
    statuses = {m.status for m in lp.probe.est if stamp_ns(m.header.stamp) > 1.6e9}
    assert statuses == {GroundEffectEstimate.STATUS_OK}  # DEGRADED for 1 s after the drop
    assert lp.observer.runtime.drops["state.future_stamp"] == 1
    assert all(math.isfinite(c.height_setpoint) for c in lp.probe.cmds)  # the law, not safe
    h = np.array([m.height for m in lp.probe.truth])
    assert np.max(np.abs(h[-50:] - H0)) < 1e-4


def test_a_forged_estimate_never_reaches_a_pump_command(loop):
    lp = loop(**ANY_SOURCE)
    lp.run_until(0.5)
    forged = GroundEffectEstimate(height=H0, velocity=0.0, ground_force=0.1)
    forged.header.stamp = to_stamp(round(lp.probe.sim_time * 1e9) + FUTURE_NS)
    lp.probe.est_pub.publish(forged)
    lp.run_until(1.5)
    assert lp.controller.counts["future_stamp"] == 1
    latest = max(_stamps(lp.probe.truth))
    assert max(_stamps(lp.probe.cmds)) <= latest  # no command carries the forged stamp
    assert sum(lp.observer.runtime.drops[f"pump_cmd.{r}"] for r in
               ("old_stamp", "future_stamp")) == 0  # the observer took every real command
    truth, est = _samples_after(lp, 0.6)
    assert len(est) >= len(truth) - 1


@pytest.mark.solo
def test_forged_and_unstamped_commands_and_states_are_dropped(loop):
    """A pump command 1000 s ahead, and unstamped (zero) pump and state messages, with the
    observer on the system clock as when it is started by hand next to a simulator."""
    lp = loop(observer={"use_sim_time": False, **ANY_SOURCE["observer"]},
              controller=ANY_SOURCE["controller"])
    lp.run_until(0.5)
    forged = PumpCommand(voltage=12.0)
    forged.header.stamp = to_stamp(round(lp.probe.sim_time * 1e9) + FUTURE_NS)
    lp.probe.pump_pub.publish(forged)
    lp.probe.pump_pub.publish(PumpCommand(voltage=9.0))  # unstamped
    lp.probe.state_pub.publish(VerticalState(height=H0, velocity=0.0))  # unstamped
    lp.run_until(1.5)
    drops = lp.observer.runtime.drops
    assert drops["pump_cmd.future_stamp"] == 1
    assert drops["pump_cmd.old_stamp"] >= 1 and drops["state.old_stamp"] >= 1
    truth, est = _samples_after(lp, 0.6)
    assert len(est) >= len(truth) - 1
    # the real commands went on being taken: none of them was dropped as old
    assert drops["pump_cmd.old_stamp"] <= 2
    assert lp.observer.runtime.counts["predicted_steps"] == 0


def test_forgeries_from_another_node_are_foreign(loop):
    """Under the default rule the observer locked onto the simulator and the controller onto
    the observer: the probe's forged state, command and estimate are counted as foreign and
    never reach the content checks, the filter or a command; the simulator's pump input
    locked onto the controller and drops the probe's command likewise."""
    lp = loop()
    lp.run_until(0.5)
    stamp = to_stamp(round(lp.probe.sim_time * 1e9) + FUTURE_NS)
    for pub, msg in ((lp.probe.state_pub, VerticalState(height=H0, velocity=0.0)),
                     (lp.probe.pump_pub, PumpCommand(voltage=12.0)),
                     (lp.probe.est_pub, GroundEffectEstimate(height=H0, ground_force=0.1))):
        msg.header.stamp = stamp
        pub.publish(msg)
    lp.run_until(1.5)
    inputs = lp.observer.inputs
    assert inputs["state"].lock.counts.foreign == 1
    assert inputs["pump_cmd"].lock.counts.foreign == 1
    assert inputs["state"].lock.describe() == "locked on /evie_sim"
    assert inputs["pump_cmd"].lock.describe() == "locked on /evie_controller"
    assert lp.controller.estimates.lock.counts.foreign == 1
    assert lp.controller.estimates.lock.describe() == "locked on /evie_observer"
    assert lp.sim.pump_input.lock.counts.foreign == 1
    assert sum(lp.observer.runtime.drops.values()) == 0
    assert lp.controller.counts["future_stamp"] == 0
    ahead = _stamps(lp.probe.cmds) > max(_stamps(lp.probe.truth))
    assert ahead.sum() == 1  # the probe's own forgery: no command of the controller's
    truth, est = _samples_after(lp, 0.6)
    assert len(est) >= len(truth) - 1
    for sub in (inputs["state"], inputs["pump_cmd"], lp.controller.estimates):
        assert sub.lock.counts.lost == 0 and sub.lock.counts.locks == 1


@pytest.mark.slow
def test_a_flood_of_bad_states_is_counted_whole_and_the_loop_goes_on(loop, ros_domain):
    """10,000 NaN states in about a second from another process: every one counted (as
    foreign, undecoded), and the loop runs on (the observer used to lose three quarters of
    them uncounted in its input queue)."""
    lp = loop()
    lp.run_until(0.3)
    state = lp.observer.inputs["state"].lock
    attacker = _flood("nan", 10000, 10000.0)
    try:
        ok = lp.spin_until(lp.executor, lambda: state.counts.foreign >= 10000, 60.0)
        lp.spin(0.5)  # nothing more comes
        attacker.wait(timeout=60)
    finally:
        stop_process(attacker)
    assert ok and attacker.returncode == 0
    assert state.counts.foreign == 10000
    assert sum(lp.observer.runtime.drops.values()) == 0  # none reached the content checks
    t_end = lp.probe.sim_time
    lp.run_until(t_end + 1.0)
    truth, est = _samples_after(lp, t_end + 0.1)
    assert len(truth) >= 90 and len(est) >= len(truth) - 1


class _Latency(Node):
    """Wall time at which each sample's truth and estimate arrive [s, monotonic]."""

    def __init__(self, **kwargs) -> None:
        super().__init__("latency_probe", **kwargs)
        self.truth: dict[int, float] = {}
        self.est: dict[int, tuple[float, int]] = {}
        self.create_subscription(SimTruth, "/evie/truth", self._on_truth, DEEP)
        self.create_subscription(GroundEffectEstimate, "/evie/estimate", self._on_est, DEEP)

    def _on_truth(self, msg: SimTruth) -> None:
        self.truth[stamp_ns(msg.header.stamp)] = time.monotonic()

    def _on_est(self, msg: GroundEffectEstimate) -> None:
        self.est[stamp_ns(msg.header.stamp)] = (time.monotonic(), msg.status)

    def lateness(self, after_ns: int) -> np.ndarray:
        """Estimate arrival minus truth arrival of each sample after ``after_ns`` [s]."""
        return np.array([self.est[k][0] - t for k, t in self.truth.items()
                         if k > after_ns and k in self.est])


@pytest.mark.solo
@pytest.mark.slow
@pytest.mark.parametrize("kind", ["valid", "nan"])
def test_a_10_khz_flood_from_another_process_costs_the_loop_nothing(loop, ros_domain,
                                                                     ros_context, kind):
    """Issue 26's flood: /evie/state at 10 kHz for 5 s from another process, valid-looking
    or NaN, into a realtime 100 Hz loop. Before, the valid flood made 621 of 707 estimates
    DEGRADED, late by 12 ms median (p99 362 ms), and caused 56 safe commands; the NaN one 243
    STALE estimates and 336 safe commands. Now every foreign message is counted, none is
    decoded, and the estimates stay OK and on time."""
    lp = loop(mode="realtime")
    probe = _Latency(context=ros_context)
    lp.executor.add_node(probe)
    lp.nodes.append(probe)
    lp.run_until(0.5)
    base_ns = round(lp.probe.sim_time * 1e9)
    lp.run_until(2.5)  # the loop's own lateness on this machine, without a flood
    state = lp.observer.inputs["state"].lock
    t0_ns = round(lp.probe.sim_time * 1e9)
    calm = probe.lateness(base_ns)
    safe0 = lp.controller.counts["safe_commands"]
    attacker = _flood(kind, 50000, 10000.0)
    try:
        ok = lp.spin_until(lp.executor, lambda: attacker.poll() is not None, 60.0)
    finally:
        stop_process(attacker)
    lp.spin(0.3)
    assert ok and attacker.returncode == 0
    assert state.counts.foreign == 50000  # each one counted, received or lost
    # no state sample lost to the flood (a pump command late on a loaded machine is the
    # load's, not the flood's: the flood is on /evie/state)
    assert {k: v for k, v in lp.observer.runtime.drops.items() if k.startswith("state.")
            and v}.keys() == set()
    assert state.counts.lost == 0 and state.describe() == "locked on /evie_sim"
    late = probe.lateness(t0_ns)
    print(f"flood {kind}: foreign {state.counts.foreign}, estimates {len(late)}, lateness "
          f"median {np.median(late) * 1e3:.2f} ms, p99 {np.percentile(late, 99) * 1e3:.2f} ms"
          f"; without the flood p99 {np.percentile(calm, 99) * 1e3:.2f} ms")
    assert len(late) >= 400 and len(calm) >= 150  # 5 s and 2 s of a 100 Hz loop
    # on time (before: median 12 ms, p99 362 ms, 621 of 707 estimates DEGRADED). Measured
    # idle: p99 1.4 to 2.2 ms against 1.3 ms without the flood. With two busy loops beside it
    # the flooding process takes its share of the two cores and the tail is the scheduler's
    # (median 0.7 to 5.8 ms, p90 7 to 31 ms, p99 10 to 65 ms; 1 to 8 ms without the flood):
    # the median is asserted against half a sample past the loop's own median lateness
    # without the flood, timed in the same run, the tail printed, and every estimate must
    # stay OK (below)
    assert np.median(late) < 0.005 + np.median(calm), (np.percentile(late, [50, 90, 99]),
                                                       np.percentile(calm, [50, 99]))
    statuses = [s for k, (_, s) in probe.est.items() if k > t0_ns]
    assert statuses.count(GroundEffectEstimate.STATUS_OK) == len(statuses)
    assert lp.controller.counts["safe_commands"] == safe0
    h = np.array([m.height for m in lp.probe.truth if stamp_ns(m.header.stamp) > t0_ns])
    assert np.max(np.abs(h - H0)) < 2e-4


def _flood(kind: str, count: int, rate_hz: float) -> subprocess.Popen:
    """A process that publishes ``count`` messages at ``rate_hz``: /evie/state ``valid``
    (the robot at 3 mm) or ``nan``, or ``pump`` /evie/pump_cmd of 1e9 V; stamped with the
    wall clock."""
    return subprocess.Popen([sys.executable, "-c", _FLOOD, kind, str(count), str(rate_hz)])


_FLOOD = """
import math, sys, time
import rclpy
from rclpy.node import Node
from evie_msgs.msg import PumpCommand, VerticalState
from rclpy.qos import QoSProfile, ReliabilityPolicy
rclpy.init()
node = Node("flood")
kind, count, rate = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
if kind == "pump":
    topic, msg = "/evie/pump_cmd", PumpCommand(voltage=1e9)
else:
    topic = "/evie/state"
    msg = VerticalState(height=math.nan if kind == "nan" else 3e-3, velocity=0.0)
# a writer that keeps all it sends (one of depth 100 drops its own oldest when it runs ahead)
pub = node.create_publisher(type(msg), topic,
                            QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE))
deadline = time.monotonic() + 20
while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
    time.sleep(0.02)
start = time.monotonic()
for i in range(count):
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.time_ns(), 10**9)
    pub.publish(msg)
    if i % 100 == 99:  # paced in bursts of 100
        time.sleep(max(0.0, start + (i + 1) / rate - time.monotonic()))
time.sleep(1.0)
rclpy.shutdown()
"""


@pytest.mark.solo
@pytest.mark.slow
def test_a_1_khz_flood_of_1e9_v_commands_never_reaches_the_pump(loop, ros_domain):
    """Issue 26: 1e9 V pump commands at 1 kHz from another process were applied (clamped to
    15 V) on 34 % of the steps, the height swinging 1.10 to 4.1 mm. The simulator's pump
    input is locked on the controller: all 3,000 are foreign, none refused or applied."""
    lp = loop(mode="realtime")
    lp.run_until(1.0)
    t0_ns = round(lp.probe.sim_time * 1e9)
    attacker = _flood("pump", 3000, 1000.0)
    try:
        ok = lp.spin_until(lp.executor, lambda: attacker.poll() is not None, 60.0)
    finally:
        stop_process(attacker)
    lp.spin(0.3)
    assert ok and attacker.returncode == 0
    pump = lp.sim.pump_input.lock
    assert pump.counts.foreign == 3000 and pump.describe() == "locked on /evie_controller"
    assert lp.sim.runtime.counters.refused == 0
    after = [m for m in lp.probe.truth if stamp_ns(m.header.stamp) > t0_ns]
    assert max(m.pump_voltage for m in after) < 15.0
    h = np.array([m.height for m in after])
    assert np.max(np.abs(h - H0)) < 2e-4


@pytest.mark.solo
@pytest.mark.slow
def test_a_frozen_simulator_turns_the_observers_diagnostics_stale(ros_context, spin_until,
                                                                  ros_domain):
    """SIGSTOP of a realtime simulator process: no sample, and no /clock either, so the
    observer judges on the wall clock; SIGCONT brings it back."""
    from evie_estimator.observer_node import ObserverNode

    sim_exe = Path(get_package_prefix("evie_sim_node")) / "lib/evie_sim_node/sim_node"
    sim = subprocess.Popen([sys.executable, str(sim_exe), "--ros-args", "-p", "rate_hz:=100.0",
                            "-p", f"net_weight:={W_NET}", "-p", "pump_timeout:=0.0"])
    observer = ObserverNode(context=ros_context, parameter_overrides=[
        Parameter("use_sim_time", value=True), Parameter("model_file", value="default")])
    probe = Probe(context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(observer)
    ex.add_node(probe)
    name = "evie_observer: estimator"

    def status() -> str:
        return probe.diag.get(name, {}).get("status", "")

    try:
        assert spin_until(ex, lambda: observer.received["state"] > 50 and status() == "OK",
                          30.0)
        sim.send_signal(signal.SIGSTOP)
        t0 = time.monotonic()
        assert spin_until(ex, lambda: status() == "STALE", 5.0)
        # sensor_timeout 0.1 s, then the next diagnostics (once a second), with a second of
        # slack for a loaded machine's executor (judged on sim time it would never come)
        assert time.monotonic() - t0 < 0.1 + 1.0 + 1.0
        assert probe.diag[name]["level"] == 2
        sim.send_signal(signal.SIGCONT)
        assert spin_until(ex, lambda: status() == "OK", 5.0)
    finally:
        sim.send_signal(signal.SIGCONT)
        stop_process(sim)
        ex.shutdown()
        observer.destroy_node()
        probe.destroy_node()


@pytest.mark.solo
@pytest.mark.slow
def test_without_a_controller_the_pump_falls_back_to_a_voltage_that_keeps_the_film(loop):
    """The controller dies; after pump_timeout the simulator's pump driver takes its safe
    voltage, 'auto': 7.98 V for this plant (12 V before round two: a +3 N, 50 ms push then
    threw the robot 180 to 236 mm off)."""
    lp = loop(mode="realtime")
    lp.run_until(1.0)
    lp.remove(lp.controller)
    fallback = lp.sim.runtime.config.pump_timeout_voltage
    assert fallback == pytest.approx(7.981, abs=1e-3)
    assert lp.spin_until(lp.executor, lambda: lp.probe.truth[-1].pump_voltage == fallback,
                         10.0)
    assert lp.sim.runtime.timed_out
    assert lp.probe.force.wait_for_service(timeout_sec=5.0)
    fut = lp.probe.force.call_async(ApplyForce.Request(force=3.0, duration=0.05))
    assert lp.spin_until(lp.executor, fut.done, 5.0) and fut.result().accepted
    t_push = lp.probe.sim_time
    lp.run_until(t_push + 3.0)
    h = np.array([m.height for m in lp.probe.truth if stamp_ns(m.header.stamp) * 1e-9
                  > t_push])
    assert h.max() < 0.04  # thrown up by the push (27 mm seen), pulled back by the suction
    assert h[-1] < 5e-3


class TestParameters:
    """Runtime sets the loop cannot survive are refused; a set is applied whole or not."""

    def test_harmful_values_are_refused(self, loop):
        lp = loop()
        lp.run_until(0.2)
        for node, name, value in ((lp.controller, "estimate_timeout", 0.001),
                                  (lp.sim, "max_step", 1e-6),
                                  (lp.sim, "net_weight", 1e9)):
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful, name
            assert name in result.reason or "out of range" in result.reason, result.reason
        lp.run_until(0.5)  # still stepping at full rate, on the old values
        assert lp.sim.runtime.params.net_weight == W_NET

    def test_a_set_is_applied_whole_or_not_at_all(self, loop):
        lp = loop()
        before = lp.observer.runtime.observer
        result = lp.observer.set_parameters_atomically(
            [Parameter("form", value="feedthrough"), Parameter("gain", value="poles"),
             Parameter("poles", value=[1.2, 0.5, 0.5, 0.5])])
        assert not result.successful and "1.2" in result.reason
        assert lp.observer.runtime.observer is before  # neither the form nor the gain moved
        assert lp.observer.get_parameter("gain").value == "kalman"
        assert lp.observer.get_parameter("form").value == "model"


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """A simulated excitation bag, the same cut inside its last chunk (no summary, earlier
    chunks whole), and one with undecodable states."""
    from mcap.reader import make_reader

    from evie_bringup.runners.scenario import load_scenario
    from evie_bringup.runners.simulate import simulate_to_bag

    tmp = tmp_path_factory.mktemp("damaged")
    scenario = tmp / "ex.yaml"
    scenario.write_text(
        "name: ex\nduration: 40.0\nmode: lockstep\nrate_hz: 100.0\nseed: 1\n"
        "controller_mode: excitation\n"
        "excitation: {voltage: [9.0, 15.0], hold: [0.4, 2.5], dither: 0.15, seed: 5}\n"
        "sim: {net_weight: 0.315, initial_height: 0.0027}\ncompression: none\n"
        "pushes: [{time: 2.0, force: -2.0, duration: 0.08}, {time: 5.0, force: 2.0, "
        "duration: 0.02}, {time: 9.0, force: -3.0, duration: 0.07}]\n")
    whole = tmp / "ex.mcap"
    simulate_to_bag(load_scenario(scenario), whole, progress=False)
    cut = tmp / "cut.mcap"
    with open(whole, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    # 40 s is about 1.6 MB: two chunks or more by size alone (768 KiB each), however fast the
    # machine writes (chunks also close by wall time): something to recover, something to lose
    assert len(chunks) >= 2
    last = chunks[-1]
    cut.write_bytes(whole.read_bytes()[: last.chunk_start_offset + last.chunk_length // 2])
    garbled = tmp / "garbled.mcap"
    _write_garbled(garbled)
    return whole, cut, garbled


@pytest.mark.slow
class TestDamagedInputs:
    """A damaged input is refused in one line that says what was recovered (a flag may
    accept it), and no failed command leaves an output behind."""

    def _run(self, exe: str, *args: str) -> tuple[int, list[str]]:
        pkg = "evie_estimator" if exe == "identify" else "evie_bringup"
        path = Path(get_package_prefix(pkg)) / "lib" / pkg / exe
        res = subprocess.run([sys.executable, str(path), *args], capture_output=True,
                             text=True, timeout=120)
        return res.returncode, [ln for ln in res.stderr.splitlines() if ln.strip()]

    def test_identify_refuses_a_truncated_bag_unless_told(self, bags, tmp_path):
        _, cut, _ = bags
        model = tmp_path / "model.yaml"
        code, err = self._run("identify", str(cut), "-o", str(model))
        assert code == 2 and len(err) == 1 and "incomplete" in err[0] and "recovered" in err[0]
        assert "--accept-damaged" in err[0] and not model.exists()
        code, _ = self._run("identify", str(cut), "-o", str(model), "--accept-damaged")
        assert code == 0 and model.is_file()

    def test_replay_refuses_a_truncated_bag_and_says_what_did_not_decode(self, bags,
                                                                          ros_domain):
        _, cut, garbled = bags
        code, err = self._run("replay", str(cut), "--rate", "0", "--quiet")
        assert code == 1 and len(err) == 1 and "--accept-damaged" in err[0]
        code, err = self._run("replay", str(garbled), "--rate", "0", "--quiet")
        assert code == 1 and len(err) == 1
        assert "did not decode" in err[0] and "/evie/state 50" in err[0]

    def test_report_leaves_nothing_behind_when_it_fails(self, bags, tmp_path):
        _, cut, _ = bags
        out = tmp_path / "report"
        code, err = self._run("report", str(cut), "-o", str(out))
        assert code == 1 and len(err) == 1 and "--accept-damaged" in err[0]
        assert not out.exists() and list(tmp_path.iterdir()) == []
        code, _ = self._run("report", str(cut), "-o", str(out), "--accept-damaged")
        assert code == 0 and (out / "summary.md").is_file()


def _write_garbled(path: Path) -> None:
    """A complete bag whose /evie/state payloads are not CDR of VerticalState."""
    from rclpy.serialization import serialize_message

    from evie_bag import BagWriter, QosProfile

    with BagWriter(path) as bag:
        bag.add_topic("/evie/state", "evie_msgs/msg/VerticalState", [QosProfile()])
        bag.add_topic("/evie/truth", "evie_msgs/msg/SimTruth", [QosProfile()])
        for k in range(50):
            t = k * 10_000_000
            bag.write("/evie/state", b"\x00\x01" * 3, t)
            truth = SimTruth(height=H0)
            truth.header.stamp = to_stamp(t)
            bag.write("/evie/truth", serialize_message(truth), t)


# ---------------------------------------------------------------- the rcl take behind its gate


@pytest.fixture
def rclpy_version(monkeypatch):
    """``rclpy_version(v)``: the take's check sees rclpy ``v`` (the rest as installed)."""
    from evie_ros_common import trusted_subscription as ts

    real = ts._package_version

    def fake(version: str) -> None:
        monkeypatch.setattr(ts, "_package_version",
                            lambda pkg: version if pkg == "rclpy" else real(pkg))
        ts.rcl_take_refusal.cache_clear()

    yield fake
    ts.rcl_take_refusal.cache_clear()


def test_the_rcl_take_uses_the_librcl_rclpy_links_on_checked_structs(loop):
    """Here (rclpy 7.1.x, the structs as the build compiled them) the inputs take from rcl,
    from the very librcl rclpy's extension loaded, and still tell publishers apart."""
    from evie_ros_common.trusted_subscription import rcl_library, rcl_take_refusal

    assert rcl_take_refusal() is None
    lib = Path(rcl_library())
    assert lib.name.startswith("librcl.so") and str(lib) in Path("/proc/self/maps").read_text()
    lp = loop()
    lp.run_until(0.3)
    for sub in (*lp.observer.inputs.values(), lp.controller.estimates, lp.sim.pump_input):
        assert sub.route == "rcl" and sub.lock.counts.locks == 1, sub.topic
        assert sub.diagnostics("x")["x take"] == "rcl (layout checked)"


def test_an_rclpy_outside_the_checked_releases_refuses_in_one_line_naming_the_way_out(
        ros_context, rclpy_version):
    from evie_controller.controller_node import ControllerNode
    from evie_estimator.observer_node import ObserverNode
    from evie_sim_node.errors import SimError
    from evie_sim_node.sim_node import SimNode

    rclpy_version("9.1.2")  # Kilted's
    why = "rclpy 9.1.2 is outside the releases it was checked on"
    with pytest.raises(SimError) as info:
        SimNode(context=ros_context)
    text = str(info.value)
    assert "\n" not in text and why in text
    assert text.endswith("pump_cmd_source: '*' takes every publisher without it")
    for make, param in ((ObserverNode, "state_source"), (ControllerNode, "estimate_source")):
        with pytest.raises(Exception) as info:  # noqa: PT011 - each node's own start error
            make(context=ros_context, parameter_overrides=[
                Parameter("model_file", value="default")])
        text = str(info.value)
        assert "\n" not in text and why in text and f"{param}: '*' takes every" in text


def test_with_every_publisher_admitted_a_refused_take_still_runs_the_loop(loop,
                                                                          rclpy_version):
    """The way out the refusal names: every ``<input>_source: '*'``. The inputs then take
    through rclpy, without GIDs (nothing counted foreign or lost), and the lockstep loop
    gives the estimates of the checked rcl take to the last bit."""
    def run() -> list[tuple]:
        lp = loop(sim={"pump_cmd_source": "*"}, **ANY_SOURCE)
        lp.run_until(0.5)
        routes = {sub.route for sub in (*lp.observer.inputs.values(), lp.controller.estimates,
                                        lp.sim.pump_input)}
        taken = lp.sim.pump_input.lock.counts.taken
        est = [(stamp_ns(e.header.stamp), e.status, e.height, e.ground_force, e.drag_force)
               for e in lp.probe.est if 0 < stamp_ns(e.header.stamp) <= 400_000_000]
        lp.close()
        return routes, taken, est

    routes, taken, checked = run()
    assert routes == {"rcl"} and taken >= 45 and len(checked) == 40
    rclpy_version("9.1.2")
    routes, taken, plain = run()
    assert routes == {"any"} and taken >= 45
    assert plain == checked
