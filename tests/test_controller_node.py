"""The controller node `evie_controller`, spun in-process.

Two rigs. ``Driver``: the test publishes estimates itself (watchdog, parameters, diagnostics,
message handling, on the system clock). ``Loop``: simulator (lockstep) + observer + controller
in one executor on sim time, the loop the stack runs, for the closed-loop claims.
The model is identified from the simulator core for the stack's plant (W_net = 0.315 N) and
written to a temporary file (the shipped default model is not needed).
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from evaluation import identify_from_plant, settling_time
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

from evie_controller.controller_node import ControllerNode
from evie_model.model_file import save_model
from evie_model.plant_params import PlantParams
from evie_msgs.msg import GroundEffectEstimate, PumpCommand, SimTruth
from evie_msgs.srv import ApplyForce
from evie_ros_common.stamps import to_stamp

QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
W_NET = 0.315
H0 = 3.0e-3


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("controller") / "identified.yaml"
    save_model(identify_from_plant(PlantParams(net_weight=W_NET), duration=60.0, seed=1), path)
    return path


def _t(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def _diag(array: DiagnosticArray) -> dict[str, str]:
    st = next(s for s in array.status if s.name.startswith("evie_controller"))
    level = int.from_bytes(st.level, "little") if isinstance(st.level, bytes) else int(st.level)
    return {"level": level, "message": st.message, **{kv.key: kv.value for kv in st.values}}


class Driver(Node):
    """Publishes estimates; collects pump commands and diagnostics."""

    def __init__(self, **kwargs) -> None:
        super().__init__("controller_test_driver", **kwargs)
        self.pub = self.create_publisher(GroundEffectEstimate, "/evie/estimate", QOS)
        self.cmds: list[PumpCommand] = []
        self.diags: list[DiagnosticArray] = []
        self.create_subscription(PumpCommand, "/evie/pump_cmd", self.cmds.append, QOS)
        self.create_subscription(DiagnosticArray, "/diagnostics", self.diags.append, 10)

    def estimate(self, t: float, X, status=GroundEffectEstimate.STATUS_OK) -> None:
        msg = GroundEffectEstimate(height=float(X[0]), velocity=float(X[1]),
                                   ground_force=float(X[2]), drag_force=float(X[3]),
                                   status=status)
        msg.header.stamp = to_stamp(round(t * 1e9))
        self.pub.publish(msg)


class Rig:
    """A controller node and a driver in one executor (system clock)."""

    def __init__(self, context, spin_until, model_file: Path, **params) -> None:
        overrides = [Parameter("model_file", value=str(model_file))]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.node = ControllerNode(context=context, parameter_overrides=overrides)
        self.driver = Driver(context=context)
        self.executor = SingleThreadedExecutor(context=context)
        for n in (self.node, self.driver):
            self.executor.add_node(n)
        self.spin_until = spin_until
        d = self.driver
        assert spin_until(self.executor, lambda: d.count_subscribers("/evie/estimate") >= 1
                          and d.count_publishers("/evie/pump_cmd") >= 1, 5.0)
        self.t = 100.0
        self.X = self.node.law.equilibrium.X.copy()

    def send(self, X=None, status=GroundEffectEstimate.STATUS_OK) -> PumpCommand:
        """One estimate (stamped 10 ms after the last) -> the command it caused."""
        self.t += 0.01
        n = len(self.driver.cmds)
        self.driver.estimate(self.t, self.X if X is None else X, status)
        assert self.spin_until(self.executor, lambda: len(self.driver.cmds) > n, 5.0)
        return self.driver.cmds[n]

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.driver.destroy_node()


@pytest.fixture
def rig(ros_context, spin_until, model_file, closing):
    return lambda **params: closing(Rig(ros_context, spin_until, model_file, **params))


class TestMessages:
    def test_one_command_per_estimate_stamped_with_it(self, rig):
        r = rig()
        v_eq = r.node.config.limits.voltage(r.node.law.equilibrium.thrust)
        cmds = [r.send() for _ in range(20)]
        assert [_t(c) for c in cmds] == pytest.approx([r.t - 0.01 * (19 - i) for i in range(20)])
        assert cmds[-1].voltage == pytest.approx(v_eq, abs=0.05)  # at the equilibrium
        assert cmds[-1].height_setpoint == pytest.approx(H0)
        assert r.node.counts["commands"] == 20

    def test_height_error_moves_the_pump_the_right_way(self, rig):
        r = rig()
        v0 = r.send().voltage
        X = r.X.copy()
        X[0] += 0.5e-3  # too high: less thrust
        assert r.send(X).voltage < v0 - 0.1

    def test_constant_mode_is_open_loop(self, rig):
        r = rig(mode="constant", constant_voltage=11.0)
        X = r.X.copy()
        X[0] += 1e-3
        c = r.send(X)
        assert c.voltage == pytest.approx(11.0) and math.isnan(c.height_setpoint)


def _auto_safe_voltage(node) -> float:
    """[V] safe_voltage 'auto' of the node's model: 20 % of thrust below its safety limit."""
    from evie_controller.config import model_net_weight
    from evie_ros_common.safety import fallback_voltage_range

    _, escape = fallback_voltage_range(model_net_weight(node.model),
                                       node.config.limits.k_thrust)
    return math.sqrt(0.8) * escape


class TestWatchdog:
    def test_stale_and_non_finite_estimates_give_safe_voltage_then_recovery(self, rig):
        r = rig()
        SAFE = r.node.config.safe_voltage
        assert SAFE == pytest.approx(_auto_safe_voltage(r.node), rel=1e-12)
        for _ in range(5):
            r.send()
        assert r.send(status=GroundEffectEstimate.STATUS_STALE).voltage == SAFE
        bad = r.X.copy()
        bad[2] = math.nan
        c = r.send(bad)
        assert c.voltage == SAFE and math.isnan(c.height_setpoint)
        back = r.send()
        assert back.voltage != SAFE and back.height_setpoint == pytest.approx(H0)
        counts = r.node.counts
        assert (counts["stale"], counts["non_finite"], counts["trips"], counts["recoveries"],
                counts["safe_commands"]) == (1, 1, 1, 1, 2)

    @pytest.mark.solo
    def test_missing_estimates_give_safe_voltage_within_the_timeout(self, rig):
        r = rig(estimate_timeout=0.2)
        SAFE = r.node.config.safe_voltage
        for _ in range(5):
            r.send()
        n = len(r.driver.cmds)
        t_last = time.monotonic()
        assert r.spin_until(r.executor, lambda: len(r.driver.cmds) > n, 2.0)
        elapsed = time.monotonic() - t_last
        assert r.driver.cmds[n].voltage == SAFE
        # at the timeout: never before it, and after it by the watchdog's tick plus what a
        # loaded machine's executor adds
        assert 0.2 - 0.05 <= elapsed <= 0.2 + 0.2
        assert r.node.counts["timeouts"] == 1
        back = r.send()
        assert back.voltage != SAFE and r.node.counts["recoveries"] == 1

    def test_out_of_order_estimates_are_dropped(self, rig):
        r = rig()
        r.send()
        n = len(r.driver.cmds)
        r.driver.estimate(r.t - 0.005, r.X)  # older than the last accepted
        r.spin_until(r.executor, lambda: r.node.counts["out_of_order"] == 1, 2.0)
        assert r.node.counts["out_of_order"] == 1 and len(r.driver.cmds) == n


class TestParameters:
    def test_setpoint_change_validated(self, rig):
        r = rig()
        ok = r.node.set_parameters([Parameter("height_setpoint", value=2.5e-3)])[0]
        assert ok.successful and r.node.law.setpoint == 2.5e-3
        bad = r.node.set_parameters([Parameter("height_setpoint", value=12e-3)])[0]
        assert not bad.successful and "usable range" in bad.reason
        assert r.node.law.setpoint == 2.5e-3
        assert r.node.get_parameter("height_setpoint").value == 2.5e-3
        high = r.node.set_parameters([Parameter("height_setpoint", value=5.0e-3)])[0]
        assert not high.successful and "no equilibrium within the voltage limits" in high.reason

    def test_mode_weights_and_gains(self, rig):
        r = rig()
        k0 = r.node.law.design.K.copy()
        assert r.node.set_parameters([Parameter("lqr.r_thrust", value=1e6)])[0].successful
        assert r.node.law.design.K[0] < k0[0]  # costlier thrust: softer gain
        assert r.node.set_parameters([Parameter("mode", value="pid")])[0].successful
        assert r.node.law.mode == "pid"
        res = r.node.set_parameters([Parameter("pid.kp", value=1e6)])[0]
        assert not res.successful and "eigenvalues" in res.reason
        res = r.node.set_parameters([Parameter("mode", value="bang-bang")])[0]
        assert not res.successful and "mode" in res.reason
        res = r.node.set_parameters([Parameter("safe_voltage", value=20.0)])[0]
        assert not res.successful and "safe_voltage" in res.reason
        assert r.node.law.mode == "pid" and r.node.counts["refused_parameters"] == 3

    def test_read_only_and_ranges(self, rig):
        r = rig()
        assert not r.node.set_parameters([Parameter("model_file", value="x.yaml")])[0].successful
        assert not r.node.set_parameters([Parameter("v_max", value=100.0)])[0].successful

    @pytest.mark.solo
    def test_diagnostics_once_a_second(self, rig):
        r = rig()
        r.send()
        start = len(r.driver.diags)
        assert r.spin_until(r.executor, lambda: len(r.driver.diags) >= start + 2, 3.5)
        stamps = [time.monotonic()]
        d = _diag(r.driver.diags[-1])
        assert d["mode"] == "lqr" and float(d["height_setpoint [m]"]) == H0
        assert int(d["commands"]) >= 1 and "closed-loop spectral radius" in d
        assert float(d["closed-loop spectral radius"]) < 1.0
        assert d["k_T [N/V^2]"].endswith("(model file)") and stamps


def _run_node(*ros_args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "evie_controller.controller_node", "--ros-args", *ros_args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60)


@pytest.mark.slow
class TestStartFailures:
    def test_missing_model_file(self, tmp_path):
        res = _run_node("-p", f"model_file:={tmp_path / 'nope.yaml'}")
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.returncode == 1 and len(lines) == 1 and "nope.yaml" in lines[0]

    def test_malformed_model_file(self, tmp_path):
        bad = tmp_path / "bad.yaml"
        bad.write_text("format: evie_lifted_model\nversion: 1\ndt: [1, 2\n")
        res = _run_node("-p", f"model_file:={bad}")
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.returncode == 1 and len(lines) == 1 and "bad.yaml" in lines[0]

    @pytest.mark.parametrize(("value", "says"), [
        ("fast", "safe_voltage must be 'auto' or a number in [0, 48], got 'fast'"),
        ("60.0", "safe_voltage = 60.0 outside [0, 48]"),
        ("12.0", "safe_voltage = 12 is outside its safe range [0, 8.86")])
    def test_a_bad_safe_voltage_at_start(self, model_file, value, says):
        res = _run_node("-p", f"model_file:={model_file}", "-p", f"safe_voltage:={value}")
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.returncode == 1 and len(lines) == 1 and says in lines[0], res.stderr

    def test_refused_setpoint_at_start(self, model_file):
        res = _run_node("-p", f"model_file:={model_file}", "-p", "height_setpoint:=0.05")
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.returncode == 1 and len(lines) == 1 and "usable range" in lines[0]


# ---------------------------------------------------------------- closed loop, lockstep


class Probe(Node):
    """Collects /evie/truth and pushes through /evie_sim/apply_force."""

    def __init__(self, **kwargs) -> None:
        super().__init__("controller_test_probe", **kwargs)
        self.truth: list[SimTruth] = []
        self.cmds: list[PumpCommand] = []
        self.create_subscription(SimTruth, "/evie/truth", self.truth.append, QOS)
        self.create_subscription(PumpCommand, "/evie/pump_cmd", self.cmds.append, QOS)
        self.force = self.create_client(ApplyForce, "/evie_sim/apply_force")

    @property
    def sim_time(self) -> float:
        return _t(self.truth[-1]) if self.truth else 0.0


class Loop:
    """Simulator (lockstep) + observer + controller + probe in one executor, sim time."""

    def __init__(self, context, spin_until, model_file: Path, mode: str = "lqr") -> None:
        from evie_estimator.observer_node import ObserverNode
        from evie_sim_node.sim_node import SimNode

        # Lockstep as the stack runs it: nothing re-published, no wall-clock timeout in the
        # loop (evie_bringup.runners.scenario.node_parameters), so the run is the same on any
        # machine.
        sim = [Parameter("mode", value="lockstep"), Parameter("rate_hz", value=100.0),
               Parameter("net_weight", value=W_NET), Parameter("initial_height", value=H0),
               Parameter("seed", value=3), Parameter("lockstep_republish_period", value=0.0)]
        common = [Parameter("use_sim_time", value=True),
                  Parameter("model_file", value=str(model_file))]
        self.observer = ObserverNode(context=context, parameter_overrides=common + [
            Parameter("input_timeout", value=2.0)])
        self.controller = ControllerNode(context=context, parameter_overrides=common + [
            Parameter("mode", value=mode), Parameter("estimate_timeout", value=2.0)])
        self.probe = Probe(context=context)
        self.sim = SimNode(context=context, parameter_overrides=sim)
        self.executor = SingleThreadedExecutor(context=context)
        for n in (self.sim, self.observer, self.controller, self.probe):
            self.executor.add_node(n)
        self.spin_until = spin_until

    def run_until(self, t: float, timeout: float = 60.0) -> None:
        assert self.spin_until(self.executor, lambda: self.probe.sim_time >= t - 1e-9,
                               timeout), f"sim time stuck at {self.probe.sim_time:.3f} s"

    def push(self, force: float, duration: float = 0.1) -> None:
        assert self.probe.force.wait_for_service(timeout_sec=5.0)
        fut = self.probe.force.call_async(ApplyForce.Request(force=force, duration=duration))
        assert self.spin_until(self.executor, fut.done, 5.0) and fut.result().accepted

    def series(self) -> tuple[np.ndarray, np.ndarray]:
        t = np.array([_t(m) for m in self.probe.truth])
        h = np.array([m.height for m in self.probe.truth])
        return t, h

    def close(self) -> None:
        self.executor.shutdown()
        for n in (self.sim, self.observer, self.controller, self.probe):
            n.destroy_node()


@pytest.fixture
def loop(ros_context, spin_until, model_file, closing):
    def make(model_file=model_file, **kw):
        return closing(Loop(ros_context, spin_until, model_file, **kw))

    return make


@pytest.mark.slow
class TestLockstepLoop:
    def test_holds_3_mm_and_recovers_from_a_push_toward_the_surface(self, loop):
        lp = loop()
        lp.run_until(2.0)
        t, h = lp.series()
        assert np.max(np.abs(h[t >= 1.0] - H0)) < 1e-4
        lp.push(-5.0)
        t_push = lp.probe.sim_time
        lp.run_until(t_push + 4.0)
        t, h = lp.series()
        after = t >= t_push
        assert h[after].min() < 0.5e-3  # the push reaches the film
        ts = settling_time(t, h - H0, t_push + 0.1, 1e-4)
        assert ts < 3.0
        # one command of the law per sample, from the first: the loop really ran in lockstep,
        # closed through the observer, and the watchdog never had to act
        # (the newest sample's command may still be in flight when run_until returns)
        stamps = [_t(m) for m in lp.probe.truth]
        cmds = [_t(c) for c in lp.probe.cmds]
        assert len(set(stamps)) == len(stamps) and len(stamps) - 1 <= len(cmds) <= len(stamps)
        assert cmds == pytest.approx(stamps[:len(cmds)], abs=1e-9)
        assert lp.controller.counts["trips"] == 0

    def test_push_away_constant_voltage_escapes_lqr_does_not(self, loop):
        results = {}
        for mode, length in (("constant", 2.0), ("lqr", 6.0)):
            lp = loop(mode=mode)
            lp.run_until(1.0)
            lp.push(5.0)
            t_push = lp.probe.sim_time
            lp.run_until(t_push + length)
            t, h = lp.series()
            results[mode] = (h[-1], settling_time(t, h - H0, t_push + 0.1, 1e-4))
            lp.close()
        assert results["constant"][0] > 0.03  # past the unstable point (~23 mm), gone
        assert results["lqr"][1] < 5.0  # back within +/-0.1 mm

    def test_setpoint_step_at_run_time(self, loop):
        lp = loop()
        lp.run_until(0.5)
        res = lp.controller.set_parameters([Parameter("height_setpoint", value=2.0e-3)])[0]
        assert res.successful
        t_step = lp.probe.sim_time
        lp.run_until(4.0)
        t, h = lp.series()
        tail = h[t >= 3.0]
        # settles at 2 mm, and the step down never overshoots upward past the old 3 mm
        # (the start's own transient, before the step, is not what this checks)
        assert np.max(np.abs(tail - 2.0e-3)) < 1e-4 and h[t >= t_step].max() < H0 + 1e-4


@pytest.mark.slow
def test_shipped_default_model_holds_and_recovers(loop):
    """The same loop on evie_estimator's shipped default model."""
    from evie_model.model_file import resolve_model_path

    path = resolve_model_path("")
    assert path.is_file(), f"no shipped default model at {path}"
    lp = loop(model_file=path)
    lp.run_until(2.0)
    lp.push(-5.0)
    t_push = lp.probe.sim_time
    lp.run_until(t_push + 4.0)
    t, h = lp.series()
    assert np.max(np.abs(h[(t >= 1.0) & (t < t_push)] - H0)) < 1e-4
    assert settling_time(t, h - H0, t_push + 0.1, 1e-4) < 3.0


class TestSafetyLimits:
    """safe_voltage 15 V sat inside its declared range [0, 48]: the pump then holds a voltage
    that can throw the robot off its film whenever the estimates stop."""

    def test_an_unsafe_safe_voltage_is_refused_at_start_and_at_run_time(self, rig,
                                                                         ros_context,
                                                                         model_file):
        from evie_controller.errors import ControllerError

        with pytest.raises(ControllerError, match=r"safe_voltage = 15 is outside its safe "
                                                  r"range \[0, \d\.\d+\].*W_net"):
            ControllerNode(context=ros_context, parameter_overrides=[
                Parameter("model_file", value=str(model_file)),
                Parameter("safe_voltage", value=15.0)])
        r = rig()
        res = r.node.set_parameters([Parameter("safe_voltage", value=15.0)])[0]
        assert not res.successful and "allow_unsafe_limits: true" in res.reason
        assert r.node.set_parameters([Parameter("safe_voltage", value=8.0)])[0].successful
        assert r.node.config.safe_voltage == 8.0

    def test_the_override_takes_it_with_a_note(self, rig):
        r = rig(safe_voltage=15.0, allow_unsafe_limits=True)
        assert r.node.config.safe_voltage == 15.0
        assert "allowed by allow_unsafe_limits" in r.node._setup.safety_note
