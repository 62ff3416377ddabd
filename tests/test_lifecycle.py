"""The observer and the controller as lifecycle nodes, driven through their services.

Every transition goes through ``/<node>/change_state`` and is checked with
``/<node>/get_state`` (lifecycle_msgs), as a lifecycle manager (the stack) drives them; what
the node publishes in each state is read from the topics. Both run the shipped default model.
The nodes are spun in-process (autostart off, as the stack starts them), except in the
standalone tests, which start the `ros2 run` executables.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

from evie_msgs.msg import GroundEffectEstimate, PumpCommand, VerticalState
from evie_ros_common.lifecycle import ERROR_KEY, STATE_KEY
from evie_ros_common.processes import stop_process
from evie_ros_common.stamps import stamp_ns, to_stamp

QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
DT_NS = 10_000_000
OBSERVER, CONTROLLER = "evie_observer", "evie_controller"
T = Transition
QUIET = 0.5  # [s] how long "nothing more" is watched for (the controller's watchdog: 0.1 s)


def _default_model() -> str:
    from evie_model.model_file import resolve_model_path

    return str(resolve_model_path("default"))


def _default_safe_voltage() -> float:
    """[V] the controller's default safe_voltage ('auto') on the shipped model."""
    from evie_controller.config import configure
    from evie_controller.parameters import resolve_values
    from evie_model.model_file import load_model

    return configure(resolve_values({}), load_model(_default_model())).config.safe_voltage


SAFE = _default_safe_voltage()


class Probe(Node):
    """The lifecycle clients of one node, its inputs, and what it publishes."""

    def __init__(self, target: str, **kwargs) -> None:
        super().__init__("lifecycle_test_probe", **kwargs)
        self.target = target
        self.change_client = self.create_client(ChangeState, f"/{target}/change_state")
        self.get_client = self.create_client(GetState, f"/{target}/get_state")
        self.param_client = self.create_client(SetParameters, f"/{target}/set_parameters")
        self.estimates: list[GroundEffectEstimate] = []
        self.cmds: list[PumpCommand] = []
        self.diags: list[dict[str, str]] = []
        if target == OBSERVER:  # its inputs in, its estimates out
            self.state_pub = self.create_publisher(VerticalState, "/evie/state", QOS)
            self.pump_pub = self.create_publisher(PumpCommand, "/evie/pump_cmd", QOS)
            self.create_subscription(GroundEffectEstimate, "/evie/estimate",
                                     self.estimates.append, QOS)
        else:
            self.estimate_pub = self.create_publisher(GroundEffectEstimate, "/evie/estimate",
                                                      QOS)
            self.create_subscription(PumpCommand, "/evie/pump_cmd", self.cmds.append, QOS)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)

    def _on_diag(self, array: DiagnosticArray) -> None:
        for st in array.status:
            if st.name.startswith(f"{self.target}:"):
                level = int.from_bytes(st.level, "little") if isinstance(st.level, bytes) \
                    else int(st.level)
                self.diags.append({"level": level, "message": st.message,
                                   **{kv.key: kv.value for kv in st.values}})


class Rig:
    """One managed node (autostart off) and its probe in one executor."""

    def __init__(self, context, spin_until, kind: str, **params) -> None:
        params = {"autostart": False, "model_file": _default_model(), **params}
        overrides = [Parameter(k, value=v) for k, v in params.items()]
        if kind == OBSERVER:
            from evie_estimator.observer_node import ObserverNode

            # sim time with no /clock: the node's clock stays at 0, so its timer never
            # publishes a prediction; estimates come on arrival only
            overrides.append(Parameter("use_sim_time", value=True))
            self.node = ObserverNode(context=context, parameter_overrides=overrides)
        else:
            from evie_controller.controller_node import ControllerNode

            self.node = ControllerNode(context=context, parameter_overrides=overrides)
        self.probe = Probe(kind, context=context)
        self.executor = SingleThreadedExecutor(context=context)
        for n in (self.node, self.probe):
            self.executor.add_node(n)
        self.spin_until = spin_until
        p = self.probe
        assert spin_until(self.executor, lambda: p.change_client.service_is_ready()
                          and p.get_client.service_is_ready()
                          and p.param_client.service_is_ready(), 10.0)
        self.k = 0

    def _call(self, client, request):
        future = client.call_async(request)
        assert self.spin_until(self.executor, future.done, 15.0), f"{client.srv_name}: no answer"
        return future.result()

    def change(self, transition: int) -> bool:
        """``change_state``'s answer."""
        return self._call(self.probe.change_client,
                          ChangeState.Request(transition=Transition(id=transition))).success

    def state(self) -> str:
        """``get_state``'s label."""
        return self._call(self.probe.get_client, GetState.Request()).current_state.label

    def set_parameter(self, name: str, value) -> tuple[bool, str]:
        res = self._call(self.probe.param_client, SetParameters.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()])).results[0]
        return res.successful, res.reason

    def diagnostics(self, predicate, timeout: float = 5.0) -> dict[str, str]:
        """The first /diagnostics status of the node from now on that satisfies predicate."""
        start = len(self.probe.diags)

        def found():
            return next((d for d in self.probe.diags[start:] if predicate(d)), None)

        assert self.spin_until(self.executor, lambda: found() is not None, timeout), \
            f"no such diagnostics; last: {self.probe.diags[-1:]}"
        return found()

    def quiet(self, count) -> bool:
        """True if ``count()`` does not grow for QUIET seconds."""
        n = count()
        return not self.spin_until(self.executor, lambda: count() > n, QUIET)

    def matched(self, topics_in: tuple[str, ...], topic_out: str) -> None:
        p = self.probe
        assert self.spin_until(self.executor, lambda: all(
            p.count_subscribers(t) >= 1 for t in topics_in)
            and p.count_publishers(topic_out) >= 1, 10.0), "probe and node did not match"

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()


@pytest.fixture
def managed(ros_context, spin_until, closing):
    return lambda kind, **params: closing(Rig(ros_context, spin_until, kind, **params))


# ---------------------------------------------------------------- the observer


def _feed_samples(r: Rig, n: int) -> list[int]:
    """``n`` samples at 3 mm: the command answering the previous one, then the sample."""
    stamps = []
    for _ in range(n):
        r.k += 1
        t = r.k * DT_NS
        pump = PumpCommand(voltage=12.0)
        pump.header.stamp = to_stamp(t - DT_NS // 2)
        r.probe.pump_pub.publish(pump)
        state = VerticalState(height=3.0e-3, velocity=0.0)
        state.header.stamp = to_stamp(t)
        r.probe.state_pub.publish(state)
        stamps.append(t)
    return stamps


def test_observer_every_transition_through_its_services(managed):
    r = managed(OBSERVER)
    node, probe = r.node, r.probe
    assert r.state() == "unconfigured"
    d = r.diagnostics(lambda d: d[STATE_KEY] == "unconfigured")
    assert d["message"] == "unconfigured: waiting for configure" and d[ERROR_KEY] == ""
    assert node.runtime is None and probe.count_publishers("/evie/estimate") == 0

    # configure: model loaded, topics made, but nothing acts
    assert r.change(T.TRANSITION_CONFIGURE) and r.state() == "inactive"
    d = r.diagnostics(lambda d: d[STATE_KEY] == "inactive")
    assert d["message"].startswith("inactive") and d["model_file"] == _default_model()
    assert node.runtime is not None
    r.matched(("/evie/state", "/evie/pump_cmd"), "/evie/estimate")
    _feed_samples(r, 5)
    assert r.spin_until(r.executor, lambda: node.lifecycle.ignored == 10, 5.0)
    assert r.quiet(lambda: len(probe.estimates)) and probe.estimates == []
    assert node.published == 0 and node.received == {"state": 0, "pump_cmd": 0,
                                                     "external_force": 0}

    # activate: one estimate per sample, stamped with it
    assert r.change(T.TRANSITION_ACTIVATE) and r.state() == "active"
    r.diagnostics(lambda d: d[STATE_KEY] == "active")
    stamps = _feed_samples(r, 5)
    assert r.spin_until(r.executor, lambda: len(probe.estimates) == 5, 10.0)
    assert [stamp_ns(e.header.stamp) for e in probe.estimates] == stamps
    assert all(math.isfinite(e.ground_force) for e in probe.estimates)

    # deactivate: silence, the inputs ignored
    assert r.change(T.TRANSITION_DEACTIVATE) and r.state() == "inactive"
    _feed_samples(r, 5)
    assert r.spin_until(r.executor, lambda: node.lifecycle.ignored == 20, 5.0)
    assert r.quiet(lambda: len(probe.estimates)) and len(probe.estimates) == 5

    # cleanup: the model and the topics released
    assert r.change(T.TRANSITION_CLEANUP) and r.state() == "unconfigured"
    assert node.runtime is None and node.model is None
    assert r.spin_until(r.executor, lambda: probe.count_publishers("/evie/estimate") == 0
                        and probe.count_subscribers("/evie/state") == 0, 5.0)

    # shutdown: finalized, and /diagnostics still says so
    assert r.change(T.TRANSITION_UNCONFIGURED_SHUTDOWN) and r.state() == "finalized"
    d = r.diagnostics(lambda d: d[STATE_KEY] == "finalized")
    assert d["message"] == "finalized: shut down"
    assert not r.change(T.TRANSITION_CONFIGURE)  # a finalized node stays so


# ---------------------------------------------------------------- the controller


def _send_estimates(r: Rig, n: int, X) -> list[int]:
    stamps = []
    for _ in range(n):
        r.k += 1
        msg = GroundEffectEstimate(height=float(X[0]), velocity=float(X[1]),
                                   ground_force=float(X[2]), drag_force=float(X[3]),
                                   status=GroundEffectEstimate.STATUS_OK)
        msg.header.stamp = to_stamp(r.k * DT_NS)
        r.probe.estimate_pub.publish(msg)
        stamps.append(r.k * DT_NS)
    return stamps


def test_controller_every_transition_through_its_services(managed):
    r = managed(CONTROLLER)
    node, cmds = r.node, r.probe.cmds
    assert r.state() == "unconfigured" and node.law is None

    assert r.change(T.TRANSITION_CONFIGURE) and r.state() == "inactive"
    X = node.law.equilibrium.X.copy()
    r.matched(("/evie/estimate",), "/evie/pump_cmd")
    _send_estimates(r, 5, X)
    assert r.spin_until(r.executor, lambda: node.lifecycle.ignored == 5, 5.0)
    assert r.quiet(lambda: len(cmds)) and cmds == []  # no command, no watchdog either

    # active: one command of the law per estimate
    assert r.change(T.TRANSITION_ACTIVATE) and r.state() == "active"
    stamps = _send_estimates(r, 5, X)
    assert r.spin_until(r.executor, lambda: len(cmds) == 5, 5.0)
    assert [stamp_ns(c.header.stamp) for c in cmds] == stamps
    assert all(c.voltage != SAFE and c.height_setpoint == pytest.approx(3e-3) for c in cmds)

    # deactivate: exactly one safe-voltage command, then silence (estimates ignored, and the
    # watchdog, whose timeout is 0.1 s, quiet)
    assert r.change(T.TRANSITION_DEACTIVATE) and r.state() == "inactive"
    assert r.spin_until(r.executor, lambda: len(cmds) == 6, 5.0)
    assert cmds[5].voltage == SAFE and math.isnan(cmds[5].height_setpoint)
    _send_estimates(r, 3, X)
    assert r.quiet(lambda: len(cmds)) and len(cmds) == 6
    assert node.counts["deactivations"] == 1 and node.lifecycle.ignored == 8

    # activated again: the law's commands, from a law designed afresh
    assert r.change(T.TRANSITION_ACTIVATE) and r.state() == "active"
    _send_estimates(r, 2, X)
    assert r.spin_until(r.executor, lambda: len(cmds) == 8, 5.0)
    assert all(c.voltage != SAFE for c in cmds[6:]) and node.counts["commands"] == 2

    # deactivate and cleanup: one more safe command, the topics released
    assert r.change(T.TRANSITION_DEACTIVATE)
    assert r.spin_until(r.executor, lambda: len(cmds) == 9, 5.0) and cmds[8].voltage == SAFE
    assert r.change(T.TRANSITION_CLEANUP) and r.state() == "unconfigured"
    assert node.law is None and node.model is None
    assert r.spin_until(r.executor, lambda: r.probe.count_publishers("/evie/pump_cmd") == 0,
                        15.0)  # the graph's news, slow on a loaded machine
    assert r.change(T.TRANSITION_UNCONFIGURED_SHUTDOWN) and r.state() == "finalized"
    assert r.quiet(lambda: len(cmds)) and len(cmds) == 9


def test_controller_shut_down_while_active_sends_the_safe_voltage_once(managed):
    r = managed(CONTROLLER)
    assert r.change(T.TRANSITION_CONFIGURE) and r.change(T.TRANSITION_ACTIVATE)
    r.matched(("/evie/estimate",), "/evie/pump_cmd")
    _send_estimates(r, 3, r.node.law.equilibrium.X)
    assert r.spin_until(r.executor, lambda: len(r.probe.cmds) == 3, 5.0)
    assert r.change(T.TRANSITION_ACTIVE_SHUTDOWN) and r.state() == "finalized"
    assert r.spin_until(r.executor, lambda: len(r.probe.cmds) == 4, 5.0)
    assert r.quiet(lambda: len(r.probe.cmds))
    assert [c.voltage == SAFE for c in r.probe.cmds] == [False, False, False, True]


# ---------------------------------------------------------------- a bad model file


@pytest.mark.parametrize("kind", [OBSERVER, CONTROLLER])
def test_a_bad_model_fails_configure_with_its_reason_until_the_path_is_fixed(
        managed, kind, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("format: evie_lifted_model\nversion: 1\ndt: [1, 2\n")
    r = managed(kind, model_file=str(bad))
    assert not r.change(T.TRANSITION_CONFIGURE)
    assert r.state() == "unconfigured"  # alive, and still unconfigured
    d = r.diagnostics(lambda d: d[ERROR_KEY] != "")
    assert d[ERROR_KEY].startswith("configure failed: ") and "bad.yaml" in d[ERROR_KEY]
    assert "\n" not in d[ERROR_KEY] and d["message"] == d[ERROR_KEY] and d["level"] == 2
    assert d[STATE_KEY] == "unconfigured"

    # model_file is read-only while configured, settable while unconfigured
    assert r.set_parameter("model_file", _default_model()) == (True, "")
    assert r.change(T.TRANSITION_CONFIGURE) and r.state() == "inactive"
    d = r.diagnostics(lambda d: d[STATE_KEY] == "inactive")
    assert d[ERROR_KEY] == "" and d["model_file"] == _default_model()
    ok, reason = r.set_parameter("model_file", str(bad))
    assert not ok and "model_file can only change while the node is unconfigured" in reason
    assert r.node.get_parameter("model_file").value == _default_model()


# ---------------------------------------------------------------- the stack's order


def test_the_stack_configures_both_then_activates_the_observer_first(ros_context,
                                                                      spin_until):
    from evie_bringup.runners.lifecycle_manager import LifecycleManager
    from evie_controller.controller_node import ControllerNode
    from evie_estimator.observer_node import ObserverNode

    params = [Parameter("autostart", value=False), Parameter("use_sim_time", value=True)]
    nodes = [ObserverNode(context=ros_context, parameter_overrides=params),
             ControllerNode(context=ros_context, parameter_overrides=params)]
    probe = Probe(OBSERVER, context=ros_context)
    seen: list[tuple[str, str]] = []
    probe.create_subscription(DiagnosticArray, "/diagnostics", lambda a: seen.extend(
        (s.name.split(":")[0], kv.value) for s in a.status for kv in s.values
        if kv.key == STATE_KEY), 10)
    executor = SingleThreadedExecutor(context=ros_context)
    for n in (*nodes, probe):
        executor.add_node(n)
    try:
        manager = LifecycleManager(probe, [OBSERVER, CONTROLLER],
                                   lambda: executor.spin_once(timeout_sec=0.02))
        manager.bring_up()
        manager.close()
        assert [n.lifecycle.state.value for n in nodes] == ["active", "active"]
        assert spin_until(executor, lambda: seen.count((CONTROLLER, "active")) >= 1, 5.0)
        changes = [s for i, s in enumerate(seen) if s[1] != "unconfigured"
                   and s not in seen[:i]]  # each (node, state) where it first appears
        assert changes[:4] == [(OBSERVER, "inactive"), (CONTROLLER, "inactive"),
                               (OBSERVER, "active"), (CONTROLLER, "active")]
    finally:
        executor.shutdown()
        for n in (*nodes, probe):
            n.destroy_node()


# ---------------------------------------------------------------- standalone (autostart)


def _start(package: str, executable: str, *ros_args: str) -> subprocess.Popen:
    exe = Path(get_package_prefix(package)) / "lib" / package / executable
    return subprocess.Popen([sys.executable, str(exe), "--ros-args", *ros_args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow  # starts two node processes (5 to 15 s)
def test_standalone_nodes_autostart_active_or_wait_unconfigured(ros_context, spin_until):
    observer = _start("evie_estimator", "observer_node")  # autostart default: true
    controller = _start("evie_controller", "controller_node", "-p", "autostart:=false")
    probe = Node("lifecycle_standalone_probe", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(probe)

    def call(client, request, again: bool = False):
        """The answer; ``again``: a question without side effects, asked again every 5 s (an
        answer can be lost while the probe's reply reader is still matching)."""
        assert spin_until(executor, client.service_is_ready, 60.0), client.srv_name
        for _ in range(3 if again else 1):
            future = client.call_async(request)
            if spin_until(executor, future.done, 5.0 if again else 15.0):
                return future.result()
            client.remove_pending_request(future)
        pytest.fail(f"{client.srv_name}: no answer")

    try:
        get = {n: probe.create_client(GetState, f"/{n}/get_state")
               for n in (OBSERVER, CONTROLLER)}
        assert call(get[OBSERVER], GetState.Request(), again=True).current_state.label == \
            "active"
        assert call(get[CONTROLLER], GetState.Request(), again=True).current_state.label == \
            "unconfigured"
        change = probe.create_client(ChangeState, f"/{CONTROLLER}/change_state")
        # a transition the state does not have is refused, and the node lives on (rclpy's
        # own service raises out of the executor there)
        assert not call(change, ChangeState.Request(
            transition=Transition(id=T.TRANSITION_ACTIVATE))).success
        assert controller.poll() is None
        for transition, label in ((T.TRANSITION_CONFIGURE, "inactive"),
                                  (T.TRANSITION_ACTIVATE, "active")):
            assert call(change, ChangeState.Request(transition=Transition(id=transition)))\
                .success
            state = call(get[CONTROLLER], GetState.Request(), again=True).current_state
            assert state.label == label
        assert observer.poll() is None and controller.poll() is None
    finally:
        executor.shutdown()
        probe.destroy_node()
        codes = [stop_process(p, signum=signal.SIGINT) for p in (observer, controller)]
    assert codes == [0, 0], [p.stderr.read() for p in (observer, controller)]
