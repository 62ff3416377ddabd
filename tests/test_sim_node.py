"""The evie_sim node spun in-process: rate, pump commands, apply_force, lockstep determinism."""

from __future__ import annotations

import math
import subprocess
import sys
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from evie_msgs.msg import PumpCommand, SimTruth, VerticalState
from evie_msgs.srv import ApplyForce
from evie_sim_node.errors import SimError
from evie_sim_node.sim_node import QOS, SimNode

# the probe keeps everything: a keep-last 10 queue could overwrite a burst of lockstep steps
# before the test's executor takes them
DEEP = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000,
                  reliability=ReliabilityPolicy.RELIABLE)


def make_sim(ctx, **params):
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    return SimNode(context=ctx, parameter_overrides=overrides)


class Probe:
    """A test node recording everything the simulator publishes."""

    def __init__(self, ctx, name="probe"):
        from rclpy.node import Node

        self.node = Node(name, context=ctx)
        self.truth: list[SimTruth] = []
        self.state: list[VerticalState] = []
        self._answered = 0  # /evie/state messages answer_new has answered
        self.clock: list[Clock] = []
        self.diag: list[DiagnosticArray] = []
        self.node.create_subscription(SimTruth, "/evie/truth", self.truth.append, DEEP)
        self.node.create_subscription(VerticalState, "/evie/state", self.state.append, DEEP)
        self.node.create_subscription(Clock, "/clock", self.clock.append, DEEP)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diag.append, DEEP)
        self.cmd = self.node.create_publisher(PumpCommand, "/evie/pump_cmd", QOS)
        self.push = self.node.create_client(ApplyForce, "/evie_sim/apply_force")

    def send(self, voltage, stamp_ns=0):
        msg = PumpCommand(voltage=voltage)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        self.cmd.publish(msg)

    def answer_new(self, voltage: float) -> None:
        """Answer every /evie/state not answered yet with ``voltage``, stamped with it (the
        lockstep simulator waits for that answer to step)."""
        for m in self.state[self._answered:]:
            self._answered += 1
            self.send(voltage, m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)

    def last_diag(self):
        return {kv.key: kv.value for kv in self.diag[-1].status[0].values}


def matched(sim, probe):
    """DDS matched every endpoint: nothing published from now on is dropped for want of one."""
    pubs = (sim._truth_pub, sim._state_pub, sim._clock_pub, sim._diag_pub, probe.cmd)
    return all(p.get_subscription_count() >= 1 for p in pubs)


@pytest.fixture
def rig(ros_context, spin_until):
    made = []

    def build(**params):
        sim = make_sim(ros_context, **params)
        probe = Probe(ros_context, name=f"probe{len(made)}")
        ex = SingleThreadedExecutor(context=ros_context)
        ex.add_node(sim)
        ex.add_node(probe.node)
        made.append((ex, sim, probe))
        assert spin_until(ex, lambda: matched(sim, probe), 5.0)
        return ex, sim, probe

    yield build
    for ex, sim, probe in made:
        ex.shutdown()
        sim.destroy_node()
        probe.node.destroy_node()


@pytest.mark.solo
def test_publishes_at_rate_hz(rig, spin_until):
    ex, sim, probe = rig(rate_hz=100.0, diagnostics_period=0.25, pump_timeout=0.0)
    assert spin_until(ex, lambda: len(probe.truth) >= 5, 5.0)
    n0, t0 = len(probe.truth), time.monotonic()
    spin_until(ex, lambda: time.monotonic() - t0 > 1.0, 2.0)
    rate = (len(probe.truth) - n0) / (time.monotonic() - t0)
    assert rate == pytest.approx(100.0, rel=0.2)
    # stamps are sim time, one step apart, and /clock and /evie/state follow them
    stamps = [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in probe.truth[-20:]]
    assert all(b - a == pytest.approx(0.01, abs=1e-9) for a, b in zip(stamps, stamps[1:],
                                                                      strict=False))
    # (a message or two may still be in flight)
    assert len(probe.state) >= len(probe.truth) - 3 and len(probe.clock) >= len(probe.truth) - 3
    # starts resting on the film (1.46 mm at 12 V with the defaults), noisy state near it
    assert probe.truth[-1].height == pytest.approx(1.4555e-3, abs=2e-6)
    assert probe.state[-1].height == pytest.approx(1.4555e-3, abs=4e-4)
    assert probe.state[-1].height_variance == pytest.approx(2.5e-9)
    assert spin_until(ex, lambda: bool(probe.diag), 2.0)
    d = probe.last_diag()
    assert d["mode"] == "realtime" and d["regime"] == "film"
    assert float(d["publish_rate_hz"]) == pytest.approx(100.0, rel=0.3)


@pytest.mark.solo
def test_reacts_to_pump_commands_timeout_and_apply_force(rig, spin_until):
    ex, sim, probe = rig(rate_hz=200.0, pump_timeout=0.1, pump_timeout_voltage=11.0,
                         diagnostics_period=0.1)
    # no command yet: after 0.1 s of sim time the fallback voltage applies
    assert spin_until(ex, lambda: probe.truth and probe.truth[-1].pump_voltage == 11.0, 3.0)
    assert probe.truth[-1].jet_force == pytest.approx(2.43e-3 * 121.0)
    probe.send(13.0)
    assert spin_until(ex, lambda: probe.truth[-1].pump_voltage == 13.0, 3.0)
    probe.send(40.0)  # above v_max: clamped
    assert spin_until(ex, lambda: probe.truth[-1].pump_voltage == 15.0, 3.0)
    for bad in (math.nan, math.inf, -1.0):
        probe.send(bad)  # refused: the voltage stays
    probe.send(0.0)
    assert spin_until(ex, lambda: probe.truth[-1].pump_voltage == 0.0, 3.0)
    assert probe.truth[-1].jet_force == 0.0
    assert spin_until(ex, lambda: probe.diag and probe.last_diag()["commands_refused"] == "3",
                      3.0)
    d = probe.last_diag()
    assert d["commands_clamped"] == "1" and d["commands_received"] == "6"
    probe.send(12.0)
    assert probe.push.wait_for_service(timeout_sec=3.0)

    def call(force, duration):
        fut = probe.push.call_async(ApplyForce.Request(force=force, duration=duration))
        assert spin_until(ex, fut.done, 3.0)
        return fut.result()

    assert not call(math.inf, 0.1).accepted
    refused = call(500.0, 0.1)
    assert not refused.accepted and "max_push_force" in refused.message
    assert not call(-1.0, 0.0).accepted
    reply = call(-2.0, 0.2)
    assert reply.accepted, reply.message
    assert spin_until(ex, lambda: probe.truth[-1].external_force == -2.0, 3.0)
    pressed = probe.truth[-1]
    assert pressed.velocity < 0.0 or pressed.height < 1.4e-3  # pushed toward the surface
    assert spin_until(ex, lambda: probe.truth[-1].external_force == 0.0, 3.0)
    assert spin_until(ex, lambda: probe.last_diag()["pushes_refused"] == "3", 3.0)


def schedule(k):
    return 12.0 + 1.5 * math.sin(0.05 * k) + (2.0 if 100 <= k < 120 else 0.0)


def run_lockstep(rig, spin_until, seed, steps=300):
    ex, sim, probe = rig(mode="lockstep", rate_hz=500.0, seed=seed,
                         lockstep_republish_period=0.05)
    answered = 0

    seen: set[int] = set()

    def respond():
        # like a controller: answer each new sample once (a re-published one is not new),
        # with a deterministic schedule, stamped with the sample's stamp
        nonlocal answered
        for m in probe.state[answered:]:
            answered += 1
            stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            if stamp not in seen and len(seen) < steps:
                probe.send(schedule(len(seen)), stamp)
                seen.add(stamp)
        return len({m.header.stamp.nanosec for m in probe.truth}) >= steps + 1

    assert spin_until(ex, respond, 20.0)
    truth = [(m.header.stamp.sec, m.header.stamp.nanosec, m.height, m.velocity,
              m.ground_force, m.drag_force, m.jet_force, m.external_force, m.contact_force,
              m.pump_voltage) for m in probe.truth]
    # a re-published sample shows up twice in a row; the plant did not step for it
    dedup = [x for i, x in enumerate(truth) if i == 0 or x != truth[i - 1]][: steps + 1]
    states = [(m.header.stamp.nanosec, m.height, m.velocity) for m in probe.state]
    states = [x for i, x in enumerate(states) if i == 0 or x != states[i - 1]][: steps + 1]
    return dedup, states, sim


@pytest.mark.slow
def test_lockstep_is_bit_identical_for_the_same_seed(rig, spin_until):
    t1, s1, sim1 = run_lockstep(rig, spin_until, seed=5)
    sim1.destroy_node()
    t2, s2, _ = run_lockstep(rig, spin_until, seed=5)
    assert len(t1) == len(t2) == 301
    assert t1 == t2 and s1 == s2
    # stamps advance exactly one 2 ms step per command
    assert [x[1] for x in t1[:4]] == [0, 2_000_000, 4_000_000, 6_000_000]
    # the command answering sample k is the voltage applied over step k -> k+1
    assert all(t1[k + 1][9] == schedule(k) for k in range(300))
    t3, s3, _ = run_lockstep(rig, spin_until, seed=6)
    assert t3 == t1 and s3 != s1  # the seed only drives the sensor noise


def test_parameters_validated(rig, spin_until, ros_context):
    with pytest.raises(SimError, match="mass"):
        make_sim(ros_context, mass=-0.3)
    with pytest.raises(SimError, match="v_max"):
        make_sim(ros_context, v_max=0.0)
    ex, sim, probe = rig(rate_hz=100.0)
    bad = sim.set_parameters([Parameter("net_weight", value=math.nan)])[0]
    assert not bad.successful and "net_weight" in bad.reason
    assert not sim.set_parameters([Parameter("rate_hz", value=10.0)])[0].successful
    good = sim.set_parameters([Parameter("net_weight", value=0.3)])[0]
    assert good.successful
    assert sim.runtime.params.net_weight == 0.3
    assert spin_until(ex, lambda: probe.truth and probe.truth[-1].net_weight == 0.3, 3.0)


@pytest.mark.parametrize(("arg", "says"), [
    ("mass:=-1.0", "mass"),
    ("pump_timeout_voltage:=fast", "pump_timeout_voltage must be 'auto' or a number in "
                                   "[0, 1000], got 'fast'"),
    ("pump_timeout_voltage:=2000.0", "pump_timeout_voltage = 2000.0 outside [0, 1000]"),
    ("pump_timeout_voltage:=[1.0]", "pump_timeout_voltage must be 'auto' or a number"),
])
def test_main_refuses_bad_parameters_in_one_line(arg, says):
    proc = subprocess.run(
        [sys.executable, "-m", "evie_sim_node.sim_node", "--ros-args", "-p", arg],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and says in lines[0], proc.stderr


#: W_net / T(12 V) of the paper's four Fig. 10 behaviours (docs/design.md).
FIG10_BETAS = (0.25, 0.5, 0.9, 1.6)


@pytest.mark.parametrize("params", [{"net_weight": beta} for beta in FIG10_BETAS]
                         + [{"roughness": 0.5}, {"roughness": 0.5, "net_weight": 0.9}],
                         ids=[f"beta{b}" for b in FIG10_BETAS] + ["rough", "rough-beta0.9"])
def test_every_fig10_weight_and_a_rough_surface_start_with_the_default_fallback(
        ros_context, params):
    """Round two's defaults refused a valid robot (net_weight 0.175 N: "pump_timeout_voltage =
    8.5 is outside its safe range [0, 6.651]"); 'auto' derives the fallback from the plant,
    20 % of thrust below its limit."""
    from evie_model.plant_params import PlantParams
    from evie_ros_common.safety import FALLBACK_THRUST_MARGIN
    from evie_sim_node.analysis import fallback_voltage_range

    if "net_weight" in params:  # beta -> W_net at 12 V
        params = {**params, "net_weight": params["net_weight"] * PlantParams().thrust(12.0)}
    sim = make_sim(ros_context, **params)
    try:
        assert sim.get_parameter("pump_timeout_voltage").value == "auto"
        film, escape = fallback_voltage_range(sim.runtime.params)
        volts = sim.runtime.config.pump_timeout_voltage
        assert (volts / escape) ** 2 == pytest.approx(1.0 - FALLBACK_THRUST_MARGIN, rel=1e-12)
        assert 0.0 < volts < escape
        if "roughness" not in params:  # docs/design.md's film: it rides it, too
            assert volts > film
    finally:
        sim.destroy_node()


def test_a_fallback_given_on_the_command_line_is_taken_and_checked(ros_context):
    sim = SimNode(context=ros_context, cli_args=[
        "--ros-args", "-p", "net_weight:=0.315", "-p", "pump_timeout_voltage:=8.0"])
    try:
        assert sim.runtime.config.pump_timeout_voltage == 8.0
        assert sim.get_parameter("pump_timeout_voltage").value == 8.0
    finally:
        sim.destroy_node()
    sim = SimNode(context=ros_context, cli_args=[
        "--ros-args", "-p", "net_weight:=0.315", "-p", "pump_timeout_voltage:=8"])  # an int
    try:
        assert sim.runtime.config.pump_timeout_voltage == 8.0
    finally:
        sim.destroy_node()
    with pytest.raises(SimError, match=r"pump_timeout_voltage = 9 is outside its safe range "
                                       r"\[0, 8.923\]"):
        SimNode(context=ros_context, cli_args=[
            "--ros-args", "-p", "net_weight:=0.315", "-p", "pump_timeout_voltage:=9.0"])


def test_lockstep_with_a_slower_sensor_advances_to_the_next_sample(rig, spin_until):
    ex, sim, probe = rig(mode="lockstep", rate_hz=500.0, sensor_rate_hz=100.0,
                         lockstep_republish_period=0.05)
    assert spin_until(ex, lambda: bool(probe.state), 5.0)
    n_truth = len({m.header.stamp.nanosec for m in probe.truth})
    for k in range(1, 4):
        probe.send(12.0, (k - 1) * 10_000_000)  # answer the latest sample, with its stamp
        assert spin_until(ex, lambda k=k: len({m.header.stamp.nanosec
                                               for m in probe.state}) > k, 3.0)
    stamps = sorted({m.header.stamp.nanosec for m in probe.state})
    assert stamps == [0, 10_000_000, 20_000_000, 30_000_000]  # 5 plant steps per command
    assert spin_until(ex, lambda: len({m.header.stamp.nanosec for m in probe.truth})
                      == n_truth + 15, 3.0)
    assert sim.runtime.counters.steps == 15
    # an answer to a sample already answered (stamped before the current one) does not step
    probe.send(12.0, 20_000_000)
    assert spin_until(ex, lambda: sim.last_diagnostics.get("commands_duplicate") == "1", 3.0)
    assert sim.runtime.counters.steps == 15


def test_config_file_documents_every_parameter_with_its_default(ros_context):
    from pathlib import Path

    import yaml

    from evie_model.plant_params import PlantParams
    from evie_sim_node.sim_config import parameter_table

    path = Path(__file__).resolve().parents[1] / "ros2_ws/src/evie_sim_node/config/sim.yaml"
    text = path.read_text()
    values = yaml.safe_load(text)["evie_sim"]["ros__parameters"]
    table = parameter_table()  # the node's own parameters and PlantParams' fields
    assert set(values) == set(table)
    for name, spec in table.items():
        assert values[name] == pytest.approx(spec.default), name
    lines = text.splitlines()
    for i, line in enumerate(lines):  # every parameter has a comment line above it
        if line.startswith("    ") and not line.lstrip().startswith("#") and ":" in line:
            assert lines[i - 1].lstrip().startswith("#"), line
    # the node starts from the file, and the file's values are the declared defaults
    sim = SimNode(context=ros_context, cli_args=["--ros-args", "--params-file", str(path)])
    try:
        assert sim.get_parameter("rate_hz").value == 200.0
        assert sim.runtime.params == PlantParams()
    finally:
        sim.destroy_node()


def test_a_paused_simulator_starts_on_request_and_stops_at_end_time(rig, spin_until):
    ex, sim, probe = rig(mode="lockstep", rate_hz=100.0, autostart=False, end_time=0.05,
                         start_settle=0.0, lockstep_republish_period=0.05)
    probe.send(12.0, 0)
    assert not spin_until(ex, lambda: bool(probe.truth), 0.3)  # paused: nothing, no step
    assert sim.runtime.counters.steps == 0 and not sim.started
    with pytest.raises(ValueError, match="/evie/nope"):
        sim.request_start({"/evie/nope": 1})
    assert "/evie/state 1/5" in sim.request_start({"/evie/state": 5})  # only one subscriber
    assert "every endpoint has matched" in sim.request_start({"/evie/state": 1})
    assert spin_until(ex, lambda: bool(probe.state), 3.0)
    assert probe.state[0].header.stamp.nanosec == 0 and sim.started
    for k in range(10):  # answer every sample; the plant stops at 0.05 s
        probe.send(12.0, k * 10_000_000)
    assert spin_until(ex, lambda: len({m.header.stamp.nanosec for m in probe.truth}) == 6, 3.0)
    assert spin_until(ex, lambda: len({m.header.stamp.nanosec for m in probe.state}) == 6, 3.0)
    spin_until(ex, lambda: False, 0.2)  # the later commands arrive, and step nothing
    assert sim.runtime.counters.steps == 5  # 0 .. 0.05 s, then commands are ignored
    assert max(m.header.stamp.nanosec for m in probe.truth) == 50_000_000
    assert spin_until(ex, lambda: sim.last_diagnostics.get("commands_ignored", "0") != "0",
                      3.0)


@pytest.mark.parametrize("rate_hz", [100.0, 1000.0])
def test_truth_impulse_equals_the_applied_impulse_through_the_node(rig, spin_until, rate_hz):
    """Pushes of 13, 25 and 137 ms, started inside steps: the sum of external_force * dt
    over the truth equals the applied impulse (docs/conventions.md: each sample reports the
    mean force over the step that led to it)."""
    ex, sim, probe = rig(mode="lockstep", rate_hz=rate_hz, pump_timeout=0.0,
                         lockstep_republish_period=0.0, autostart=False, start_settle=0.0)
    assert probe.push.wait_for_service(timeout_sec=5.0)
    dt = 1.0 / rate_hz
    pushes = [(0.0213, -2.0, 0.013), (0.1057, 1.0, 0.025), (0.2031, -1.0, 0.137)]
    for start, force, duration in pushes:
        fut = probe.push.call_async(ApplyForce.Request(force=force, duration=duration,
                                                       start_time=start))
        assert spin_until(ex, fut.done, 3.0) and fut.result().accepted, fut.result().message
    # overlapping pushes are limited in sum: 49 N more would exceed 50 N over the third push
    fut = probe.push.call_async(ApplyForce.Request(force=-49.5, duration=0.01, start_time=0.25))
    assert spin_until(ex, fut.done, 3.0) and not fut.result().accepted
    assert "max_push_force" in fut.result().message
    sim.request_start()
    steps = int(round(0.5 * rate_hz))
    assert spin_until(ex, lambda: probe.answer_new(12.0) or len(probe.truth) >= steps + 1,
                      30.0)
    stamps = [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in probe.truth]
    assert len(set(stamps)) == len(stamps)  # each sample once
    impulse = sum(m.external_force for m in probe.truth) * dt
    applied = sum(force * duration for _, force, duration in pushes)
    assert impulse == pytest.approx(applied, abs=1e-9)


def test_a_diverged_simulation_stops_and_goes_on_once_good_values_are_set(rig, spin_until):
    """A contact spring too stiff for the RK4 step (both values in range) blows the
    integration up: the simulator stops and says so, and once the values are set back it
    restarts the body from its initial state (it stayed stopped for good before)."""
    ex, sim, probe = rig(mode="lockstep", rate_hz=100.0, lockstep_republish_period=0.0,
                         autostart=False, start_settle=0.0, pump_timeout=0.0,
                         diagnostics_period=0.1)
    sim.request_start()
    answered = 0

    def answer() -> None:
        nonlocal answered
        for m in probe.state[answered:]:
            answered += 1
            probe.send(12.0, m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)

    assert spin_until(ex, lambda: answer() or len(probe.truth) > 20, 10.0)
    result = sim.set_parameters_atomically([
        Parameter("contact_stiffness", value=1e8), Parameter("max_step", value=2e-3),
        Parameter("net_weight", value=50.0)])
    assert result.successful
    assert spin_until(ex, lambda: answer() or any(
        "diverged" in d.status[0].message for d in probe.diag[-3:]), 20.0)
    stopped = len(probe.truth)
    result = sim.set_parameters_atomically([
        Parameter("contact_stiffness", value=5e4), Parameter("max_step", value=1e-3),
        Parameter("net_weight", value=0.56)])
    assert result.successful
    assert spin_until(ex, lambda: answer() or len(probe.truth) > stopped + 20, 10.0)
    heights = [m.height for m in probe.truth]
    assert all(math.isfinite(h) and abs(h) <= 100.0 for h in heights)
    assert abs(heights[-1]) < 0.05  # restarted from the film, not from the blow-up


def test_force_steps_and_pushes_are_limited_together_through_the_node(rig, spin_until):
    """Ten persistent +50 N steps and a 50 N push, through apply_force: one step accepted,
    the rest refused against max_push_force (50 N), the truth's force never above it."""
    ex, sim, probe = rig(mode="lockstep", rate_hz=100.0, pump_timeout=0.0,
                         lockstep_republish_period=0.0, autostart=False, start_settle=0.0)
    assert probe.push.wait_for_service(timeout_sec=5.0)
    answers = []
    for i in range(10):
        fut = probe.push.call_async(ApplyForce.Request(force=50.0, start_time=0.05 + 0.01 * i,
                                                       persistent=True))
        assert spin_until(ex, fut.done, 3.0)
        answers.append(fut.result())
    fut = probe.push.call_async(ApplyForce.Request(force=50.0, duration=0.05, start_time=0.2))
    assert spin_until(ex, fut.done, 3.0)
    answers.append(fut.result())
    assert [a.accepted for a in answers] == [True] + [False] * 10
    assert all("exceeds max_push_force 50.0 N" in a.message for a in answers[1:])
    sim.request_start()
    assert spin_until(ex, lambda: probe.answer_new(12.0) or len(probe.truth) >= 31, 30.0)
    assert max(abs(m.external_force) for m in probe.truth) == pytest.approx(50.0)


def test_harmful_values_inside_the_ranges_are_refused_unless_overridden(ros_context):
    """pump_timeout_voltage 1000 V (the fallback became 15 V: a +3 N push threw the robot to
    240 mm) and max_push_force 1e4 N sat inside their declared ranges: now refused at start
    and at run time, in one line that names the safe range, unless the read-only
    allow_unsafe_limits is set."""
    from rclpy.parameter import Parameter

    from evie_sim_node.errors import SimError

    with pytest.raises(SimError, match=r"pump_timeout_voltage = 1000 is outside its safe range "
                                       r"\[0, 8.923\].*allow_unsafe_limits: true"):
        make_sim(ros_context, net_weight=0.315, pump_timeout_voltage=1000.0)
    with pytest.raises(SimError, match=r"max_push_force = 10000 is outside its safe range"):
        make_sim(ros_context, max_push_force=1e4)
    sim = make_sim(ros_context, net_weight=0.315, pump_timeout_voltage=8.5)
    try:
        for name, value in (("pump_timeout_voltage", 15.0), ("max_push_force", 1e4),
                            ("net_weight", 0.2)):  # lighter: 8.5 V would throw it off
            res = sim.set_parameters([Parameter(name, value=value)])[0]
            assert not res.successful and "safe range" in res.reason, (name, res.reason)
        assert sim.set_parameters([Parameter("pump_timeout_voltage", value=8.0)])[0].successful
        # back to auto, the lighter robot is taken: the fallback follows it down
        assert sim.set_parameters([Parameter("pump_timeout_voltage", value="auto")])[0]\
            .successful
        assert sim.set_parameters([Parameter("net_weight", value=0.2)])[0].successful
        assert sim.runtime.config.pump_timeout_voltage == pytest.approx(6.360, abs=1e-3)
        res = sim.set_parameters([Parameter("allow_unsafe_limits", value=True)])[0]
        assert not res.successful  # read-only: only at start
    finally:
        sim.destroy_node()
    sim = make_sim(ros_context, net_weight=0.315, pump_timeout_voltage=15.0,
                   allow_unsafe_limits=True)
    try:
        assert sim._setup.notes and "allowed by allow_unsafe_limits" in sim._setup.notes[0]
    finally:
        sim.destroy_node()
