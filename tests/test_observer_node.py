"""The observer node `evie_observer`, spun in-process: timing, bad input, STALE, parameters.

Most tests drive the node as the lockstep simulator does, on sim time: the test publishes one
sample's inputs and waits until the node has them, publishes the sample (the node estimates
it on arrival), then advances /clock to it (which publishes the prediction of a sample that
had no measurement, a whole step late). The model is a synthetic lifted model written to a
temporary file (fast and independent of identification); the fit tests with the simulator
use the shipped default model (test_observer_fit below).
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from evie_estimator.observer_node import ObserverNode
from evie_estimator.observers.lifted_observer import LiftedObserver
from evie_model.lifted import lift
from evie_model.model_file import save_model
from evie_msgs.msg import GroundEffectEstimate, PumpCommand, SimTruth, VerticalState
from evie_ros_common.stamps import to_stamp

DT = 0.01
DT_NS = 10_000_000
KT = 2.43e-3
QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def synthetic_model(dt: float = DT):
    """A stable lifted model scaled like EVIE near its film (mm, cm/s, tenths of N)."""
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
        source={"thrust_coefficient": KT, "note": "synthetic test model"},
    )


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("observer") / "synthetic.yaml"
    save_model(synthetic_model(), path)
    return path


class Driver(Node):
    """Publishes /clock and the observer's inputs; collects estimates and diagnostics."""

    def __init__(self, **kwargs) -> None:
        super().__init__("observer_test_driver", **kwargs)
        self.clock_pub = self.create_publisher(Clock, "/clock", 10)
        self.state_pub = self.create_publisher(VerticalState, "/evie/state", QOS)
        self.pump_pub = self.create_publisher(PumpCommand, "/evie/pump_cmd", QOS)
        self.truth_pub = self.create_publisher(SimTruth, "/evie/truth", QOS)
        self.estimates: list[GroundEffectEstimate] = []
        self.diagnostics: list[DiagnosticArray] = []
        self.create_subscription(GroundEffectEstimate, "/evie/estimate",
                                 self.estimates.append, QOS)
        self.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 10)

    def clock(self, t_ns: int) -> None:
        self.clock_pub.publish(Clock(clock=to_stamp(t_ns)))

    def state(self, t_ns: int, h: float, w: float) -> None:
        msg = VerticalState(height=float(h), velocity=float(w))
        msg.header.stamp = to_stamp(t_ns)
        self.state_pub.publish(msg)

    def pump(self, t_ns: int, v: float) -> None:
        msg = PumpCommand(voltage=float(v))
        msg.header.stamp = to_stamp(t_ns)
        self.pump_pub.publish(msg)

    def truth(self, t_ns: int, f_ext: float) -> None:
        msg = SimTruth(external_force=float(f_ext))
        msg.header.stamp = to_stamp(t_ns)
        self.truth_pub.publish(msg)


class Rig:
    """An observer node and a driver in one executor, stepped in lockstep on sim time."""

    def __init__(self, context, spin_until, model_file: Path, **params) -> None:
        overrides = [Parameter("use_sim_time", value=True),
                     Parameter("model_file", value=str(model_file))]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.node = ObserverNode(context=context, parameter_overrides=overrides)
        self.driver = Driver(context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.driver)
        self.spin_until = spin_until
        d = self.driver

        def matched() -> bool:
            return (all(d.count_subscribers(t) >= 1 for t in
                        ("/clock", "/evie/state", "/evie/pump_cmd"))
                    and d.count_publishers("/evie/estimate") >= 1)

        assert spin_until(self.executor, matched, 5.0), "driver and observer did not match"
        self.k = 0

    def step(self, h=None, w=None, v=None, f_ext=None) -> list[GroundEffectEstimate]:
        """One model step: inputs of sample k (None: not sent), the sample, /clock to it.

        Returns the estimates the node published during the step: normally the one of
        sample k, on its arrival; the prediction of the previous sample when that had no
        measurement; none when this one has none (its prediction comes a step later).
        """
        self.k += 1
        t = self.k * DT_NS
        node, drv = self.node, self.driver
        n = len(drv.estimates)
        want = node.received
        if v is not None:
            drv.pump(t - DT_NS // 2, v)  # the command answering the previous sample
            want["pump_cmd"] += 1
        if f_ext is not None:
            drv.truth(t, f_ext)
            want["external_force"] += 1
        assert self.spin_until(self.executor, lambda: node.received == want, 5.0), (
            f"inputs of step {self.k} not received: {node.received} != {want}")
        if h is not None:
            drv.state(t, h, w)
            want["state"] += 1
            assert self.spin_until(self.executor, lambda: node.received == want, 5.0), (
                f"sample {self.k} not received")
        ticks = node.ticks
        drv.clock(t)
        assert self.spin_until(
            self.executor,
            lambda: node.ticks > ticks and not node.runtime.pending
            and len(drv.estimates) == node.published, 5.0,
        ), f"step {self.k}: no tick, or estimates not delivered"
        return drv.estimates[n:]

    def step1(self, **inputs) -> GroundEffectEstimate:
        """A step that must publish exactly one estimate."""
        got = self.step(**inputs)
        assert len(got) == 1, f"step {self.k}: {len(got)} estimates"
        return got[0]

    def diagnostics(self, predicate, timeout=4.0):
        """The first diagnostics status published from now on that satisfies predicate."""
        start = len(self.driver.diagnostics)

        def found():
            return any(predicate(_diag_values(d)) for d in self.driver.diagnostics[start:])

        assert self.spin_until(self.executor, found, timeout), "no matching diagnostics"
        return next(_diag_values(d) for d in self.driver.diagnostics[start:]
                    if predicate(_diag_values(d)))

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.driver.destroy_node()


def _ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _diag_values(array: DiagnosticArray) -> dict[str, str]:
    st = next(s for s in array.status if s.name.startswith("evie_observer"))
    return {"level": int.from_bytes(st.level, "little") if isinstance(st.level, bytes)
            else int(st.level), "message": st.message, **{kv.key: kv.value for kv in st.values}}


@pytest.fixture
def rig(ros_context, spin_until, model_file, closing):
    return lambda **params: closing(Rig(ros_context, spin_until, model_file, **params))


def _record(model, N=300, seed=2):
    """Voltages and measured h, w of a noisy run of the synthetic model."""
    rng = np.random.default_rng(seed)
    V = np.repeat(rng.uniform(10.0, 14.0, N // 30 + 1), 30)[:N]
    U = np.column_stack([KT * V**2, np.zeros(N)])
    x = np.zeros(4)
    Ym = np.empty((N, 2))
    for k in range(N):
        du = U[k] - model.u0
        y = model.y0 + model.C @ x + model.D @ du
        Ym[k] = y[:2] + rng.normal(size=2) * [5e-5, 2e-3]
        x = model.A @ x + model.B @ du + 0.01 * rng.normal(size=4)
    return V, U, Ym


class TestEstimates:
    def test_publishes_the_cores_estimate_on_arrival_stamped_with_the_sample(self, rig):
        model = synthetic_model()
        V, U, Ym = _record(model, N=60)
        r = rig()
        got = []
        for k in range(60):
            # the command for sample k is issued before it, so it is in effect at sample k
            got.append(r.step1(h=Ym[k, 0], w=Ym[k, 1], v=V[k]))
        assert [_ns(e) for e in got] == [(k + 1) * DT_NS for k in range(60)]
        assert all(math.isnan(e.external_force) for e in got)  # no external force input
        assert all(e.status == GroundEffectEstimate.STATUS_OK for e in got[1:])
        X = np.array([[e.height, e.velocity, e.ground_force, e.drag_force] for e in got])
        Xb, nu = LiftedObserver(model).run(Ym, U)
        np.testing.assert_allclose(X, Xb, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose([e.innovation_height for e in got[1:]], nu[1:, 0],
                                   rtol=1e-9, atol=1e-15)
        assert all(math.isnan(e.external_force) for e in got)  # no external force input

    def test_known_external_force_is_an_input(self, rig):
        model = synthetic_model()
        V, U, Ym = _record(model, N=40)
        F = np.where(np.arange(40) >= 20, -2.0, 0.0)
        # the spike gate off: the record has no such push, so it would hold samples; this
        # test is of the force's way into the core
        r = rig(external_force_topic="/evie/truth", spike_gate=0.0)
        got = [r.step1(h=Ym[k, 0], w=Ym[k, 1], v=V[k], f_ext=F[k]) for k in range(40)]
        X = np.array([[e.height, e.velocity, e.ground_force, e.drag_force] for e in got])
        # /evie/truth's force of a sample is its mean over the step that led to it: the input
        # of that very sample (docs/conventions.md)
        Xb, _ = LiftedObserver(model).run(Ym, np.column_stack([U[:, 0], F]))
        np.testing.assert_allclose(X, Xb, rtol=1e-9, atol=1e-12)
        Xz, _ = LiftedObserver(model).run(Ym, U)
        assert np.abs(Xb[25:] - Xz[25:]).max() > 1e-3  # the force made a difference
        # each estimate carries the force it was formed with (a controller's measured
        # disturbance)
        assert [e.external_force for e in got] == pytest.approx(F.tolist(), abs=1e-12)


@pytest.fixture(scope="module")
def dictionary_model_file(tmp_path_factory) -> Path:
    """A dictionary-lifted model (with the lifted one it carries) of the simulator's plant,
    identified from 60 s of excitation without ROS."""
    from evaluation import identification_data

    from evie_estimator.identification.pipeline import identify
    from evie_estimator.identification.records import Record
    from evie_model.plant_params import PlantParams

    u, y = identification_data(PlantParams(net_weight=0.315), DT, 60.0,
                               np.random.default_rng(4))
    rec = Record(np.arange(len(u)) * DT, u, y, "plant", np.sqrt(u[:, 0] / KT))
    ident = identify([rec], dt=DT, form="dictionary",
                     dictionary_options={"n_rbf": 10, "ridge": 1e-4})
    path = tmp_path_factory.mktemp("observer") / "dictionary.yaml"
    save_model(ident.model.with_(source={**ident.model.source, "thrust_coefficient": KT}),
               path)
    return path


def _plant_record(N: int, seed: int):
    """Voltages, pushes and noisy h, w of the simulator's plant (a run the model never saw)."""
    from evaluation import identification_data

    from evie_model.plant_params import PlantParams

    u, y = identification_data(PlantParams(net_weight=0.315), DT, N * DT + 1.5,
                               np.random.default_rng(seed))
    u, y = u[60:60 + N], y[60:60 + N]  # from 0.6 s: the first push comes at 1 s
    rng = np.random.default_rng(seed + 1)
    Ym = y[:, :2] + rng.normal(size=(N, 2)) * [5e-5, 1.939e-3]
    return np.sqrt(u[:, 0] / KT), u, Ym


class TestDictionaryForm:
    def test_publishes_the_dictionary_observers_estimate(self, ros_context, spin_until,
                                                         dictionary_model_file):
        from evie_estimator.observers.dictionary_observer import DictionaryObserver
        from evie_model.model_file import load_model

        model = load_model(dictionary_model_file)
        V, U, Ym = _plant_record(150, seed=8)
        assert np.any(U[:, 1] != 0)  # a push, known to the observer
        r = Rig(ros_context, spin_until, dictionary_model_file,
                external_force_topic="/evie/truth")
        try:
            got = [r.step1(h=Ym[k, 0], w=Ym[k, 1], v=V[k], f_ext=U[k, 1]) for k in range(150)]
        finally:
            r.close()
        X = np.array([[e.height, e.velocity, e.ground_force, e.drag_force] for e in got])
        Xb, nu = DictionaryObserver(model).run(Ym, U)
        np.testing.assert_allclose(X, Xb, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose([e.innovation_height for e in got[1:]], nu[1:, 0],
                                   rtol=1e-9, atol=1e-15)
        assert [e.external_force for e in got] == pytest.approx(U[:, 1].tolist(), abs=1e-12)

    def test_out_of_range_height_is_degraded_and_counted(self, ros_context, spin_until,
                                                         dictionary_model_file):
        from evie_model.model_file import load_model

        hi = load_model(dictionary_model_file).dictionary.height_range[1]
        # the innovation test off (beyond its safety limit: the override), so that only the
        # height's range can make the estimate DEGRADED
        r = Rig(ros_context, spin_until, dictionary_model_file, innovation_threshold=1e12,
                allow_unsafe_limits=True)
        try:
            before = [r.step1(h=2.5e-3, w=0.0, v=12.0) for _ in range(5)]
            out = r.step1(h=hi + 5e-3, w=0.0, v=12.0)
            assert all(e.status == GroundEffectEstimate.STATUS_OK for e in before[1:])
            assert out.status == GroundEffectEstimate.STATUS_DEGRADED
            assert r.node.runtime.counts["out_of_range"] == 1
            values = r.diagnostics(lambda v: "out_of_range" in v)
            assert values["out_of_range"] == "1"
        finally:
            r.close()

    def test_lifted_forms_from_the_same_file(self, ros_context, spin_until,
                                            dictionary_model_file):
        from evie_estimator.observers.gains import ObserverConfig
        from evie_model.model_file import load_model

        model = load_model(dictionary_model_file)
        V, U, Ym = _plant_record(40, seed=9)
        r = Rig(ros_context, spin_until, dictionary_model_file, form="paper")
        try:
            got = [r.step1(h=Ym[k, 0], w=Ym[k, 1], v=V[k]) for k in range(40)]
            assert isinstance(r.node.runtime.observer, LiftedObserver)
        finally:
            r.close()
        X = np.array([[e.height, e.velocity, e.ground_force, e.drag_force] for e in got])
        U0 = np.column_stack([U[:, 0], np.zeros(40)])
        Xb, _ = LiftedObserver(model.lifted, ObserverConfig(feedthrough=False)).run(Ym, U0)
        np.testing.assert_allclose(X, Xb, rtol=1e-9, atol=1e-12)

    def test_a_form_the_file_does_not_hold_stops_the_node(self, ros_context, model_file):
        overrides = [Parameter("model_file", value=str(model_file)),
                     Parameter("form", value="dictionary")]
        with pytest.raises(ValueError, match="form 'dictionary'.*no dictionary"):
            ObserverNode(context=ros_context, parameter_overrides=overrides)


class TestBadInput:
    @pytest.mark.parametrize("h, w, key", [
        (math.nan, 0.0, "state_dropped_non_finite"),
        (2e-3, math.inf, "state_dropped_non_finite"),
        (5.0, 0.0, "state_dropped_out_of_range"),
        (2e-3, -30.0, "state_dropped_out_of_range"),
    ])
    def test_bad_measurement_dropped_counted_estimate_finite(self, rig, h, w, key):
        model = synthetic_model()
        V, U, Ym = _record(model, N=30)
        r = rig()
        for k in range(10):
            r.step(h=Ym[k, 0], w=Ym[k, 1], v=V[k])
        bad = [e for j in range(3) for e in r.step(h=h, w=w, v=V[10 + j])]
        good = [e for k in range(13, 30) for e in r.step(h=Ym[k, 0], w=Ym[k, 1], v=V[k])]
        # one estimate per sample: a bad sample is answered at once with its prediction
        assert len(bad) == 3 and len(bad) + len(good) == 20
        for e in bad + good:
            vals = [e.height, e.velocity, e.ground_force, e.drag_force]
            assert all(math.isfinite(x) for x in vals)
        assert all(e.status == GroundEffectEstimate.STATUS_DEGRADED for e in bad)
        assert good[0].status == GroundEffectEstimate.STATUS_DEGRADED  # 1 s after a drop
        assert [_ns(e) for e in bad] == [11 * DT_NS, 12 * DT_NS, 13 * DT_NS]
        assert _ns(good[0]) == 14 * DT_NS and _ns(good[-1]) == 30 * DT_NS
        d = r.diagnostics(lambda v: v.get(key) == "3")
        assert d["state_received"] == "30"

    def test_old_stamps_are_dropped(self, rig):
        model = synthetic_model()
        V, U, Ym = _record(model, N=12)
        r = rig()
        for k in range(10):
            r.step1(h=Ym[k, 0], w=Ym[k, 1], v=V[k])
        # a repeated and an older sample: both dropped, the estimate goes on predicting
        r.driver.state(10 * DT_NS, 1e-3, 0.0)
        r.driver.state(5 * DT_NS, 1e-3, 0.0)
        r.driver.pump(2 * DT_NS, 11.0)
        assert r.spin_until(r.executor, lambda: r.node.received["state"] == 12
                            and r.node.received["pump_cmd"] == 11, 5.0)
        assert r.step() == []  # no new measurement: the period waits
        e = r.step1()  # ... and is predicted at the next tick
        assert e.status == GroundEffectEstimate.STATUS_DEGRADED and math.isfinite(e.height)
        assert _ns(e) == 11 * DT_NS
        d = r.diagnostics(lambda v: v.get("state_dropped_old_stamp") == "2")
        assert d["pump_cmd_dropped_old_stamp"] == "1"

    def test_bad_pump_commands_are_dropped(self, rig):
        model = synthetic_model()
        V, U, Ym = _record(model, N=12)
        r = rig()
        for k in range(5):
            r.step(h=Ym[k, 0], w=Ym[k, 1], v=V[k])
        e1 = r.step1(h=Ym[5, 0], w=Ym[5, 1], v=math.nan)
        e2 = r.step1(h=Ym[6, 0], w=Ym[6, 1], v=1e4)
        assert math.isfinite(e1.ground_force) and math.isfinite(e2.ground_force)
        d = r.diagnostics(lambda v: v.get("pump_cmd_dropped_non_finite") == "1")
        assert d["pump_cmd_dropped_out_of_range"] == "1"

    def test_stale_within_timeout_plus_one_tick_and_recovery(self, rig):
        model = synthetic_model()
        V, U, Ym = _record(model, N=40)
        timeout = 0.05
        r = rig(sensor_timeout=timeout)
        for k in range(10):
            r.step1(h=Ym[k, 0], w=Ym[k, 1], v=V[k])
        last_rx = r.node.get_clock().now().nanoseconds  # sample 10 arrived at this sim time
        outage = []
        published_at = []
        for k in range(10, 20):  # no measurements for 0.1 s; the ticks go on
            got = r.step(v=V[k])
            outage += got
            published_at += [r.k * DT_NS] * len(got)
        assert len(outage) == 9  # one per period, each one tick late
        for e in outage:
            assert all(math.isfinite(x) for x in (e.height, e.ground_force, e.drag_force))
        assert [_ns(e) for e in outage] == [(11 + j) * DT_NS for j in range(9)]
        stale_at = [t for t, e in zip(published_at, outage, strict=True)
                    if e.status == GroundEffectEstimate.STATUS_STALE]
        assert stale_at and stale_at[0] <= last_rx + timeout * 1e9 + DT_NS
        assert stale_at[0] > last_rx + timeout * 1e9 - DT_NS // 2
        ok_before = [e for t, e in zip(published_at, outage, strict=True) if t < stale_at[0]]
        assert all(e.status == GroundEffectEstimate.STATUS_OK for e in ok_before)
        assert all(e.status == GroundEffectEstimate.STATUS_STALE
                   for t, e in zip(published_at, outage, strict=True) if t >= stale_at[0])
        r.diagnostics(lambda v: v["status"] == "STALE" and v["level"] == 2)
        back = r.step(h=Ym[20, 0], w=Ym[20, 1], v=V[20])
        assert [e.status for e in back] == [GroundEffectEstimate.STATUS_OK]
        assert _ns(back[0]) == 21 * DT_NS
        assert r.node.runtime.status(r.node.get_clock().now().nanoseconds).name == "OK"
        # one episode; /diagnostics judges on the wall clock, and no sample comes any more
        d = r.diagnostics(lambda v: "stale_episodes" in v)
        assert d["stale_episodes"] == "1" and d["status"] == "STALE"


class TestParameters:
    def test_gain_change_redesigns_and_bad_poles_are_refused(self, rig):
        r = rig()
        node = r.node
        res = node.set_parameters([Parameter("gain", value="poles"),
                                   Parameter("poles", value=[0.5, 0.5, 0.6, 0.6])])
        assert all(x.successful for x in res)
        est = node.runtime.observer
        np.testing.assert_allclose(np.sort(np.abs(est.gains.poles)), [0.5, 0.5, 0.6, 0.6],
                                   atol=1e-6)
        res = node.set_parameters([Parameter("poles", value=[1.2, 0.5, 0.5, 0.5])])
        assert not res[0].successful and "1.2" in res[0].reason
        assert node.runtime.observer is est
        res = node.set_parameters([Parameter("form", value="sideways")])
        assert not res[0].successful
        res = node.set_parameters([Parameter("height_min", value=0.5)])
        assert not res[0].successful and "height_min" in res[0].reason

    def test_read_only_and_ranges(self, rig):
        r = rig()
        res = r.node.set_parameters([Parameter("model_file", value="/tmp/x.yaml")])
        assert not res[0].successful
        res = r.node.set_parameters([Parameter("sensor_timeout", value=-1.0)])
        assert not res[0].successful
        res = r.node.set_parameters([Parameter("sensor_timeout", value=0.2)])
        assert res[0].successful and r.node.runtime.config.sensor_timeout == 0.2


class TestStartup:
    def _run(self, *ros_args: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "evie_estimator.observer_node", "--ros-args", *ros_args]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=60)

    def test_config_file_loads_with_the_declared_defaults(self, ros_context, model_file):
        from ament_index_python.packages import get_package_share_directory

        from evie_estimator.observer_node import PARAMETERS

        cfg = Path(get_package_share_directory("evie_estimator")) / "config" / "observer.yaml"
        node = ObserverNode(context=ros_context,
                            cli_args=["--ros-args", "--params-file", str(cfg)],
                            parameter_overrides=[Parameter("model_file", value=str(model_file))])
        try:
            for name, spec in PARAMETERS.items():
                if name != "model_file":
                    assert node.get_parameter(name).value == spec.default, name
        finally:
            node.destroy_node()

    @pytest.mark.slow
    def test_a_start_value_outside_its_range_is_named_with_its_value(self, model_file):
        res = self._run("-p", f"model_file:={model_file}", "-p", "sensor_timeout:=100.0")
        assert res.returncode != 0
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1, res.stderr
        assert lines[0].endswith("sensor_timeout = 100.0 outside [0.001, 60]"), lines[0]

    @pytest.mark.slow
    def test_an_ekf_plant_file_that_is_a_fifo_or_huge_is_refused_at_once(self, tmp_path,
                                                                         model_file):
        import os
        import time

        fifo = tmp_path / "plant.yaml"
        os.mkfifo(fifo)  # opened for reading it would block the start for ever
        big = tmp_path / "big.yaml"
        big.write_text("mass: 0.3\n" + "# padding\n" * 600_000)  # 6 MB
        for path, words in ((fifo, "not a regular file"), (big, "more than the 262,144")):
            t0 = time.perf_counter()
            res = self._run("-p", f"model_file:={model_file}", "-p", "estimator:=ekf",
                            "-p", f"ekf_plant_file:={path}")
            lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
            assert res.returncode != 0 and len(lines) == 1, res.stderr
            assert words in lines[0] and time.perf_counter() - t0 < 30.0

    @pytest.mark.slow
    def test_missing_model_file(self, tmp_path):
        res = self._run("-p", f"model_file:={tmp_path / 'nope.yaml'}")
        assert res.returncode != 0
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "nope.yaml" in lines[0] and "does not exist" in lines[0]

    @pytest.mark.slow
    def test_malformed_model_file(self, tmp_path):
        bad = tmp_path / "bad.yaml"
        bad.write_text("format: evie_lifted_model\nversion: 1\ndt: [1, 2\n")
        res = self._run("-p", f"model_file:={bad}")
        assert res.returncode != 0
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "bad.yaml" in lines[0]

    @pytest.mark.slow
    def test_dictionary_that_does_not_match_its_matrices(self, tmp_path,
                                                       dictionary_model_file):
        doc = yaml.safe_load(dictionary_model_file.read_text())
        d = doc["dictionary"]
        for key in ("centres", "widths"):
            d[key].pop()
        for key in ("names", "input_names", "check"):
            d.pop(key)
        bad = tmp_path / "mismatch.yaml"
        bad.write_text(yaml.safe_dump(doc, sort_keys=False))
        res = self._run("-p", f"model_file:={bad}")
        assert res.returncode != 0
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1, res.stderr
        assert "mismatch.yaml" in lines[0] and "dictionary: describes 28 observables" in \
            lines[0]

    @pytest.mark.parametrize("edit, params, match", [
        (("outputs: [height, velocity, ground_force, drag_force]",
          "outputs: [height, velocity, ground_force]"), {}, "shape"),
        (("outputs: [height, velocity, ground_force, drag_force]",
          "outputs: [velocity, height, ground_force, drag_force]"), {}, "outputs"),
        (("inputs: [thrust, external_force]", "inputs: [thrust, wind]"), {}, "wind"),
        (None, {"period": 0.02}, "does not match the timer period"),
        (("dt: 0.01", "dt: -0.01"), {}, "dt"),
    ])
    def test_incompatible_model_stops_the_node(self, ros_context, tmp_path, model_file, edit,
                                               params, match):
        path = tmp_path / "edited.yaml"
        text = model_file.read_text()
        if edit is not None:
            assert edit[0] in text
            text = text.replace(edit[0], edit[1])
        path.write_text(text)
        overrides = [Parameter("model_file", value=str(path))]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        with pytest.raises(ValueError, match=match):
            ObserverNode(context=ros_context, parameter_overrides=overrides)


# ------------------------------------------------------------------ with the simulator
DEFAULT_MODEL = None


def default_model_path() -> Path | None:
    """The shipped default model, or None while identification has not shipped it."""
    from evie_model.model_file import resolve_model_path

    try:
        path = resolve_model_path("default")
    except Exception:  # noqa: BLE001 - no share directory: not installed
        return None
    return path if path.is_file() else None


class LockstepRun:
    """Simulator (lockstep, 100 Hz) + observer nodes + an open-loop pump driver.

    The test loop is the driver: for each sample it waits until every observer published
    its estimate of that sample, applies a push that is due (ApplyForce, from the next step),
    then sends the pump command stamped with the sample, which makes the simulator step.
    """

    def __init__(self, context, spin_until, observers: dict[str, dict], sim_params=None):
        from evie_msgs.srv import ApplyForce
        from evie_sim_node.sim_node import QOS as SIM_QOS
        from evie_sim_node.sim_node import SimNode

        self.spin_until = spin_until
        self.executor = SingleThreadedExecutor(context=context)
        self.sim = SimNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in {"mode": "lockstep", "rate_hz": 100.0,
                                               "seed": 7, **(sim_params or {})}.items()])
        self.observers: dict[str, ObserverNode] = {}
        for name, params in observers.items():
            topic = f"/evie/estimate/{name}"
            self.observers[name] = ObserverNode(
                context=context,
                cli_args=["--ros-args", "-r", f"__node:=evie_observer_{name}",
                          "-r", f"/evie/estimate:={topic}"],
                parameter_overrides=[Parameter("use_sim_time", value=True)]
                + [Parameter(k, value=v) for k, v in params.items()])
        self.probe = Node("observer_fit_probe", context=context)
        deep = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.truth: dict[int, SimTruth] = {}
        self.state: list[int] = []
        self.est: dict[str, dict[int, GroundEffectEstimate]] = {n: {} for n in observers}
        self.probe.create_subscription(SimTruth, "/evie/truth",
                                       lambda m: self.truth.__setitem__(_ns(m), m), deep)
        self.probe.create_subscription(VerticalState, "/evie/state",
                                       lambda m: self.state.append(_ns(m)), deep)
        for name in observers:
            self.probe.create_subscription(
                GroundEffectEstimate, f"/evie/estimate/{name}",
                lambda m, n=name: self.est[n].__setitem__(_ns(m), m), deep)
        self.cmd = self.probe.create_publisher(PumpCommand, "/evie/pump_cmd", SIM_QOS)
        self.push = self.probe.create_client(ApplyForce, "/evie_sim/apply_force")
        self.ApplyForce = ApplyForce
        for node in (self.sim, *self.observers.values(), self.probe):
            self.executor.add_node(node)
        assert spin_until(self.executor, lambda: self.cmd.get_subscription_count() >= 1
                          + len(observers) and self.push.service_is_ready(), 10.0)
        self.waits = 0

    def run(self, duration: float, voltage, pushes=()):
        """``voltage(t)`` [V] for the interval after sample t; pushes [(t, force, duration)]."""
        pending = sorted(pushes)
        steps = int(round(duration * 100))
        done = 0
        while done <= steps:
            assert self.spin_until(self.executor, lambda d=done: len(self.state) > d, 5.0), (
                f"no sample {done}")
            t_ns = self.state[done]
            if done > 0:  # the first sample comes before any tick: no estimate for it
                ok = self.spin_until(self.executor, lambda s=t_ns: all(
                    s in e for e in self.est.values()), 2.0)
                self.waits += not ok
            t = t_ns * 1e-9
            while pending and pending[0][0] <= t + 1e-9:
                _, force, dur = pending.pop(0)
                fut = self.push.call_async(self.ApplyForce.Request(force=force, duration=dur))
                assert self.spin_until(self.executor, fut.done, 5.0) and fut.result().accepted
            msg = PumpCommand(voltage=float(voltage(t)))
            msg.header.stamp = to_stamp(t_ns)
            self.cmd.publish(msg)
            done += 1
        # the last estimates
        self.spin_until(self.executor, lambda: all(self.state[-1] in e
                                                   for e in self.est.values()), 2.0)

    def arrays(self, name: str, t_min: float = 0.1):
        """Truth Y, estimates X and the push mask on the stamps both have (from t_min)."""
        est = self.est[name]
        stamps = sorted(s for s in est if s in self.truth and s >= t_min * 1e9)
        Y = np.array([[self.truth[s].height, self.truth[s].velocity,
                       self.truth[s].ground_force, self.truth[s].drag_force] for s in stamps])
        X = np.array([[est[s].height, est[s].velocity, est[s].ground_force, est[s].drag_force]
                      for s in stamps])
        f = np.array([self.truth[s].external_force for s in stamps])
        push = (f != 0) | np.concatenate([[False], f[:-1] != 0])
        return np.array(stamps), Y, X, push

    def close(self):
        self.executor.shutdown()
        for node in (self.sim, *self.observers.values(), self.probe):
            node.destroy_node()


#: The plant the default model was identified on (evie_bringup scenarios/excitation.yaml).
MODEL_PLANT = {"net_weight": 0.315, "initial_height": 0.0027}


def held_out_voltage(t: float) -> float:
    """Pump steps: 12 V, 11 V at 1.5 s, 13 V at 3 s, 12 V at 4.5 s."""
    return 12.0 if t < 1.5 else 11.0 if t < 3.0 else 13.0 if t < 4.5 else 12.0


#: Push-release toward the surface (the paper's 5 N, 0.1 s), a weaker one, one away from it.
HELD_OUT_PUSHES = [(0.8, -5.0, 0.1), (2.3, -3.0, 0.08), (3.8, 2.0, 0.02)]


FIT_OBSERVERS = {
    "known": {"external_force_topic": "/evie/truth"},
    "known_paper": {"external_force_topic": "/evie/truth", "form": "paper"},
    "known_ekf": {"external_force_topic": "/evie/truth", "estimator": "ekf"},
    "unknown": {},
    "unknown_paper": {"form": "paper"},
    "unknown_ekf": {"estimator": "ekf", "ekf_disturbance": True},
}


def fit_table(context, spin_until, model_path: Path, plant_file: Path,
              observers=FIT_OBSERVERS):
    """Run the held-out scenario once with every observer; fit % of Fg, Fd per observer
    (whole run and outside the push windows). ``plant_file``: the EKF's physics."""
    from evie_model.linsys import nrmse_fit

    params = {}
    for name, p in observers.items():
        params[name] = {"model_file": str(model_path), **p}
        if p.get("estimator") == "ekf":
            params[name]["ekf_plant_file"] = str(plant_file)
    run = LockstepRun(context, spin_until, params, sim_params=MODEL_PLANT)
    try:
        run.run(5.5, held_out_voltage, HELD_OUT_PUSHES)
        table = {}
        for name in observers:
            stamps, Y, X, push = run.arrays(name)
            table[name] = {"whole": nrmse_fit(Y, X), "outside": nrmse_fit(Y[~push], X[~push]),
                           "samples": len(stamps), "finite": bool(np.all(np.isfinite(X)))}
        return table, run.waits
    finally:
        run.close()


def format_fit_table(table) -> str:
    lines = ["observer         Fg whole  Fd whole  Fg outside  Fd outside  samples"]
    for name, r in table.items():
        w, o = r["whole"], r["outside"]
        lines.append(f"{name:15s} {w[2]:8.1f}  {w[3]:8.1f}  {o[2]:10.1f}  {o[3]:10.1f}  "
                     f"{r['samples']:7d}")
    return "\n".join(lines)


@pytest.fixture(scope="module")
def default_fit(tmp_path_factory, spin_until):
    """The fit table of the held-out run with the shipped default model (run once)."""
    path = default_model_path()
    assert path is not None, "the default model is not installed (scripts/setup.sh)"
    plant = tmp_path_factory.mktemp("plant") / "plant.yaml"
    plant.write_text(f"net_weight: {MODEL_PLANT['net_weight']}\n")
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        table, waits = fit_table(context, spin_until, path, plant)
    finally:
        rclpy.try_shutdown(context=context)
    print("\n" + format_fit_table(table))
    return table, waits


@pytest.mark.slow
class TestWithSimulator:
    """Held-out run on the default model's plant (beta 0.9): pump steps 12-11-13-12 V, the
    paper's 5 N push toward the surface, a 3 N one, a 2 N push away (none in the model's
    data). Observers: the lifted model in both forms and the physics EKF, push known (from
    /evie/truth) and unknown, all on the same run."""

    def test_every_observer_runs_and_the_lifted_model_beats_its_floor(self, default_fit):
        table, waits = default_fit
        assert waits == 0  # every observer published an estimate for every sample
        assert all(r["finite"] and r["samples"] >= 540 for r in table.values())
        # Floors a few points under what the default model gives (a regression guard);
        # the physics EKF shows what the estimation itself can reach on this run.
        assert table["known"]["whole"][2] >= 50.0 and table["known"]["whole"][3] >= 20.0
        assert table["known_ekf"]["whole"][2] >= 90.0
        assert table["unknown"]["whole"][2] < table["known"]["whole"][2]

    def test_replayed_bag_reproduces_the_recorded_estimates(self, ros_context, spin_until,
                                                            tmp_path, model_file):
        """Record a run (simulator, observer, pump steps and pushes, push unknown), then
        replay the bag's /evie/state and /evie/pump_cmd into a fresh observer: the same
        estimates, sample by sample."""
        from rclpy.serialization import deserialize_message

        from evie_bag import BagReader
        from evie_bringup.bag_tools.record import Recorder

        path = default_model_path() or model_file
        bag = tmp_path / "observer_run.mcap"
        run = LockstepRun(ros_context, spin_until, {"rec": {"model_file": str(path)}})
        recorder = Recorder(str(bag), context=ros_context, parameter_overrides=[
            Parameter("use_sim_time", value=True), Parameter("discovery_period", value=0.05)])
        run.executor.add_node(recorder)
        wanted = {"/evie/state", "/evie/pump_cmd", "/evie/estimate/rec"}
        try:
            assert spin_until(run.executor, lambda: wanted <= set(recorder.recording), 10.0)
            run.run(3.0, held_out_voltage, HELD_OUT_PUSHES[:2])
            assert spin_until(run.executor, lambda: recorder.counts().get(
                "/evie/estimate/rec", 0) >= len(run.est["rec"]), 5.0)
            summary = recorder.close()
        finally:
            run.executor.remove_node(recorder)
            recorder.destroy_node()
            run.close()
        assert summary.complete

        types = {"/evie/state": VerticalState, "/evie/pump_cmd": PumpCommand,
                 "/evie/estimate/rec": GroundEffectEstimate}
        with BagReader(bag) as reader:
            msgs = [(raw.topic, deserialize_message(raw.data, types[raw.topic]))
                    for raw in reader.messages(list(types))]
        states = [m for t, m in msgs if t == "/evie/state"]
        pumps = [m for t, m in msgs if t == "/evie/pump_cmd"]
        recorded = {_ns(m): m for t, m in msgs if t == "/evie/estimate/rec"}
        assert len(states) >= 290 and len(recorded) >= 290

        # Replay in lockstep on the bag's time: the commands stamped before a sample, the
        # sample, then /clock at its stamp; the fresh observer's estimate of it comes back.
        r = Rig(ros_context, spin_until, path)
        replayed = {}
        sent = 0
        for st in states:
            t = _ns(st)
            while sent < len(pumps) and _ns(pumps[sent]) < t:
                r.driver.pump_pub.publish(pumps[sent])
                sent += 1
            want = {**r.node.received, "pump_cmd": sent, "state": r.node.received["state"] + 1}
            r.driver.state_pub.publish(st)
            assert spin_until(r.executor, lambda w=want: r.node.received == w, 5.0)
            n, ticks = len(r.driver.estimates), r.node.ticks
            r.driver.clock(t)
            assert spin_until(r.executor, lambda k=ticks, t0=(t == 0): (
                r.node.ticks > k or t0) and len(r.driver.estimates) == r.node.published, 5.0)
            for e in r.driver.estimates[n:]:
                replayed[_ns(e)] = e
        r.close()
        _assert_same_estimates(recorded, replayed, min_common=len(recorded) - 1)

        # The same with the bringup replay tool at the recorded speed, /clock from the bag:
        # timing is not lockstep any more, but estimates are made on the samples' stamps.
        from evie_bringup.bag_tools.replay import Replayer

        # (a command late against its sample is waited for: the inputs, not the timing, make
        # the estimate; a sample late against /clock goes out as a prediction first, then as
        # a correction, which by_tool keeps)
        fresh = Rig(ros_context, spin_until, path, input_timeout=1.0)
        replayer = Replayer(str(bag), topics=["/evie/state", "/evie/pump_cmd"], rate=1.0,
                            clock=100.0, context=ros_context)
        fresh.executor.add_node(replayer)
        try:
            assert spin_until(fresh.executor, lambda: replayer.wait_for_subscribers(1, 0.0),
                              5.0)
            replayer.start()
            assert spin_until(fresh.executor, lambda: replayer.wait(0.0) is not None, 15.0)
            spin_until(fresh.executor, lambda: False, 0.2)  # the last estimate
        finally:
            replayer.stop()
            fresh.executor.remove_node(replayer)
            replayer.destroy_node()
            fresh.close()
        by_tool = {}
        for e in fresh.driver.estimates:
            by_tool[_ns(e)] = e  # the last one per stamp: a late sample's update wins
        _assert_same_estimates(recorded, by_tool, min_common=int(0.95 * len(recorded)))


def _assert_same_estimates(recorded: dict, replayed: dict, min_common: int) -> None:
    common = sorted(set(recorded) & set(replayed))
    assert len(common) >= min_common, f"{len(common)} common stamps of {len(recorded)}"
    fields = ("status", "height", "velocity", "ground_force", "drag_force",
              "innovation_height", "innovation_velocity")
    for s in common:
        a, b = recorded[s], replayed[s]
        for f in fields:
            assert getattr(a, f) == pytest.approx(getattr(b, f), rel=1e-12, abs=1e-15), (
                f"{f} at {s * 1e-9:.2f} s")


def test_an_innovation_threshold_that_never_flags_is_refused_unless_overridden(
        ros_context, spin_until, model_file):
    """innovation_threshold 1e12 sat inside its declared range: DEGRADED could never flag a
    model mismatch. Refused at start and at run time beyond 100, unless the override."""
    from evie_estimator.errors import ObserverError

    with pytest.raises(ObserverError, match=r"innovation_threshold = 1e\+12 is outside its "
                                            r"safe range \[0, 100\]"):
        ObserverNode(context=ros_context, parameter_overrides=[
            Parameter("model_file", value=str(model_file)),
            Parameter("innovation_threshold", value=1e12)])
    r = Rig(ros_context, spin_until, model_file)
    try:
        res = r.node.set_parameters([Parameter("innovation_threshold", value=1e12)])[0]
        assert not res.successful and "safe range" in res.reason
        assert r.node.set_parameters([Parameter("innovation_threshold", value=50.0)])[0] \
            .successful
    finally:
        r.close()
    r = Rig(ros_context, spin_until, model_file, innovation_threshold=1e12,
            allow_unsafe_limits=True)
    r.close()
