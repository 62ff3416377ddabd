"""The workspace itself: generated interfaces, middleware round trip, `ros2 run` layout and the
nodes' shipped parameter files, setup."""

from __future__ import annotations

import math
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import rclpy
import yaml
from ament_index_python.packages import get_package_prefix, get_package_share_directory
from catkin_pkg.package import parse_package
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import parameter_value_to_python
from rclpy.serialization import deserialize_message, serialize_message

from evie_msgs.msg import GroundEffectEstimate, PumpCommand, SimTruth, VerticalState
from evie_msgs.srv import ApplyForce
from evie_ros_common.processes import stop_process

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ["evie_msgs", "evie_rmw_layout", "evie_ros_common", "evie_bag", "evie_model",
            "evie_sim_node", "evie_estimator", "evie_controller", "evie_bringup"]
# Every executable named in docs/design.md: (package, executable).
EXECUTABLES = [
    ("evie_sim_node", "sim_node"),
    ("evie_estimator", "observer_node"),
    ("evie_estimator", "identify"),
    ("evie_controller", "controller_node"),
    ("evie_bringup", "stack"),
    ("evie_bringup", "record"),
    ("evie_bringup", "replay"),
    ("evie_bringup", "report"),
    ("evie_bringup", "info"),
    ("evie_bringup", "export"),
    ("evie_bringup", "import"),
]

# Each node's executable, its shipped parameter file, its node name, and one parameter with a
# value other than the file's: (package, executable, config file, node, (name, value)).
NODE_CONFIGS = [
    ("evie_sim_node", "sim_node", "sim.yaml", "evie_sim", ("rate_hz", 100.0)),
    ("evie_estimator", "observer_node", "observer.yaml", "evie_observer",
     ("sensor_timeout", 0.2)),
    ("evie_controller", "controller_node", "controller.yaml", "evie_controller",
     ("estimate_timeout", 0.2)),
]
#: Parameters every rclpy node declares itself.
ROS_PARAMETERS = {"use_sim_time", "start_type_description_service"}


def _filled(msg_type, values: dict):
    msg = msg_type()
    for name, value in values.items():
        setattr(msg, name, value)
    return msg


def _fields_equal(a, b) -> bool:
    for name in a.get_fields_and_field_types():
        va, vb = getattr(a, name), getattr(b, name)
        if isinstance(va, float):
            if not (va == vb or (math.isnan(va) and math.isnan(vb))):
                return False
        elif va != vb:
            return False
    return True


ROUND_TRIP_CASES = [
    (VerticalState, {"height": 1.5e-3, "velocity": -0.02, "height_variance": 2.5e-9,
                     "velocity_variance": 1e-6}),
    (SimTruth, {"height": 2.5e-3, "velocity": 0.01, "ground_force": -0.31, "drag_force": 0.004,
                "jet_force": 0.35, "external_force": -5.0, "contact_force": 0.0,
                "net_weight": 0.56, "pump_voltage": 12.0}),
    (GroundEffectEstimate, {"status": GroundEffectEstimate.STATUS_DEGRADED, "height": 3e-3,
                            "velocity": float("nan"), "ground_force": 0.1, "drag_force": -0.2,
                            "innovation_height": 1e-5, "innovation_velocity": -1e-4}),
    (PumpCommand, {"voltage": 11.25, "height_setpoint": 3e-3}),
    (ApplyForce.Request, {"force": -5.0, "duration": 0.1}),
    (ApplyForce.Response, {"accepted": False, "message": "force must be finite"}),
]


@pytest.mark.parametrize(("msg_type", "values"), ROUND_TRIP_CASES,
                         ids=[c[0].__name__ for c in ROUND_TRIP_CASES])
def test_message_round_trips_through_cdr(msg_type, values):
    msg = _filled(msg_type, values)
    if "header" in msg.get_fields_and_field_types():
        msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345_000_000
        msg.header.frame_id = "evie/surface"
    data = serialize_message(msg)
    back = deserialize_message(data, msg_type)
    assert _fields_equal(msg, back)
    for name, value in values.items():
        got = getattr(back, name)
        assert got == value or (isinstance(value, float) and math.isnan(value) and math.isnan(got))


def test_every_message_has_a_header_first():
    for msg_type in (VerticalState, SimTruth, GroundEffectEstimate, PumpCommand):
        fields = list(msg_type.get_fields_and_field_types().items())
        assert fields[0] == ("header", "std_msgs/Header"), msg_type.__name__


def test_estimate_status_constants_are_distinct():
    names = ("STATUS_OK", "STATUS_STALE", "STATUS_DEGRADED")
    values = [getattr(GroundEffectEstimate, n) for n in names]
    assert values == [0, 1, 2]


def test_every_msg_field_states_its_unit():
    share = Path(get_package_share_directory("evie_msgs"))
    for path in [*sorted(share.glob("msg/*.msg")), *sorted(share.glob("srv/*.srv"))]:
        for line in path.read_text().splitlines():
            code = line.split("#", 1)[0].strip()
            if not code or code.startswith("std_msgs/Header") or "=" in code:
                continue
            kind = code.split()[0]
            if kind.startswith("float"):
                assert "[" in line.split("#", 1)[1], f"{path.name}: no unit on '{line}'"


def test_publisher_and_subscription_exchange_vertical_state(ros_context, spin_until):
    node = rclpy.create_node("workspace_probe", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    received: list[VerticalState] = []
    node.create_subscription(VerticalState, "/evie/state", received.append, 10)
    pub = node.create_publisher(VerticalState, "/evie/state", 10)
    sent = _filled(VerticalState, {"height": 2.75e-3, "velocity": -0.0125})
    sent.header.stamp.sec = 7

    def publish_and_check() -> bool:
        pub.publish(sent)
        return bool(received)

    try:
        assert spin_until(executor, publish_and_check, timeout=10.0)
    finally:
        executor.shutdown()
        node.destroy_node()
    got = received[0]
    assert (got.height, got.velocity, got.header.stamp.sec) == (2.75e-3, -0.0125, 7)


@pytest.mark.parametrize(("package", "executable"), EXECUTABLES,
                         ids=[f"{p}/{e}" for p, e in EXECUTABLES])
def test_ros2_run_finds_the_executable(package, executable):
    # `ros2 run PKG EXE` resolves get_package_prefix(PKG)/lib/PKG/EXE.
    path = Path(get_package_prefix(package)) / "lib" / package / executable
    assert path.is_file(), f"{path} missing"
    assert path.stat().st_mode & stat.S_IXUSR, f"{path} not executable"


def _flat(tree: dict, prefix: str = "") -> dict:
    """A parameter file's nested ``ros__parameters`` as dotted names (``lqr.q_height``)."""
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


@pytest.mark.slow
@pytest.mark.parametrize(("package", "executable", "config", "node_name", "changed"),
                         NODE_CONFIGS, ids=[c[1] for c in NODE_CONFIGS])
def test_ros2_run_with_the_shipped_params_file_declares_its_values(
        package, executable, config, node_name, changed, tmp_path, ros_context, spin_until):
    """The executable `ros2 run` starts, given the shipped file and a second file that changes
    one value: the node declares every parameter the file lists, with the file's values (the
    changed one the second file's), and no other of its own."""
    shipped = Path(get_package_share_directory(package)) / "config" / config
    doc = yaml.safe_load(shipped.read_text())
    assert list(doc) == [node_name]
    expected = _flat(doc[node_name]["ros__parameters"])
    name, value = changed
    assert name in expected and expected[name] != value
    expected[name] = value
    second = tmp_path / "changed.yaml"
    second.write_text(yaml.safe_dump({node_name: {"ros__parameters": {name: value}}}))
    exe = Path(get_package_prefix(package)) / "lib" / package / executable
    log = tmp_path / "node.log"
    with log.open("w") as out:
        proc = subprocess.Popen([sys.executable, str(exe), "--ros-args", "--params-file",
                                 str(shipped), "--params-file", str(second)],
                                stdout=out, stderr=subprocess.STDOUT)
    node = rclpy.create_node("params_probe", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)

    def call(client, request):
        future = client.call_async(request)
        assert spin_until(executor, future.done, 10.0), f"{client.srv_name}: no answer"
        return future.result()

    try:
        lister = node.create_client(ListParameters, f"/{node_name}/list_parameters")
        getter = node.create_client(GetParameters, f"/{node_name}/get_parameters")
        up = spin_until(executor, lambda: (proc.poll() is not None or lister.service_is_ready()
                                           and getter.service_is_ready()), 60.0)
        assert proc.poll() is None, f"{executable} exited: {log.read_text()}"
        assert up, f"{executable}: no parameter services"
        names = call(lister, ListParameters.Request()).result.names
        assert set(names) - ROS_PARAMETERS == set(expected)
        values = call(getter, GetParameters.Request(names=list(expected))).values
        got = dict(zip(expected, (parameter_value_to_python(v) for v in values), strict=True))
        for key, want in expected.items():
            if isinstance(want, list):
                assert list(got[key]) == pytest.approx(want), key
            else:
                assert got[key] == pytest.approx(want) and type(got[key]) is type(want), key
    finally:
        executor.shutdown()
        node.destroy_node()
        stop_process(proc)


@pytest.mark.parametrize("package", PACKAGES)
def test_package_manifest_is_format_3_and_installed(package):
    share = Path(get_package_share_directory(package))
    manifest = parse_package(share / "package.xml")
    assert manifest.package_format == 3
    assert manifest.name == package
    build_type = manifest.get_build_type()
    cmake = ("evie_msgs", "evie_rmw_layout")  # rosidl; the compiler's struct layouts
    assert build_type == ("ament_cmake" if package in cmake else "ament_python")


def _run_setup(env_overrides: dict[str, str], path: str | None = None):
    env = {k: v for k, v in os.environ.items() if k != "EVIE_PYTHON"}
    env.update(env_overrides)
    if path is not None:
        env["PATH"] = path
    return subprocess.run(["/bin/bash", str(REPO / "scripts" / "setup.sh")], env=env,
                          capture_output=True, text=True, timeout=60)


def test_setup_fails_loudly_without_python_311(tmp_path):
    fake = tmp_path / "python3.11"
    fake.write_text("#!/bin/sh\nexit 1\n")
    fake.chmod(0o755)
    result = _run_setup({"EVIE_PYTHON": str(fake)})
    assert result.returncode != 0
    assert "is not Python 3.11" in result.stderr


def test_setup_fails_loudly_without_cmake(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("dirname",):
        (bin_dir / tool).symlink_to(subprocess.check_output(["which", tool], text=True).strip())
    result = _run_setup({"EVIE_PYTHON": sys.executable}, path=str(bin_dir))
    assert result.returncode != 0
    assert "cmake not found" in result.stderr
