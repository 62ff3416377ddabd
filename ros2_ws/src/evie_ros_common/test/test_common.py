"""The shared plumbing without a spinning node: parameter tables, descriptors, stamps, domain
reservations, the discovery range, diagnostics and safe file reads."""

from __future__ import annotations

import os
import socket
import subprocess
from pathlib import Path

import pytest
from rcl_interfaces.msg import FloatingPointRange, IntegerRange
from rclpy.parameter import Parameter

from evie_ros_common.diagnostics import WARN, diagnostic_array
from evie_ros_common.errors import FileRefusedError, ParameterValueError
from evie_ros_common.files import read_text_file
from evie_ros_common.node_params import descriptor, merge_changes
from evie_ros_common.param_table import AUTO, MAX_STRING, Param, coerce, quote, resolve
from evie_ros_common.processes import discovery_range, reserve_domain
from evie_ros_common.stamps import stamp_ns, to_stamp

REPO = Path(__file__).resolve().parents[4]

TABLE = {
    "rate": Param(100.0, "[Hz] loop rate", (1.0, 2000.0)),
    "depth": Param(10, "queue depth", (1, 1000)),
    "mode": Param("lqr", "law", choices=("lqr", "pid")),
    "poles": Param([0.5, 0.5], "observer poles", (0.0, 0.999)),
    "log": Param(False, "log each step"),
    "fallback": Param(AUTO, "[V] fallback; auto = derived", (0.0, 48.0), auto=True),
}


class TestParamTable:
    def test_resolve_coerces_and_keeps_defaults(self):
        v = resolve(TABLE, {"rate": 200, "poles": [0, 0.9]})
        assert v == {"rate": 200.0, "depth": 10, "mode": "lqr", "poles": [0.0, 0.9],
                     "log": False, "fallback": "auto"}
        assert isinstance(v["rate"], float) and isinstance(v["poles"][0], float)

    @pytest.mark.parametrize("name, value, words", [
        ("rate", 5000.0, "rate must be in [1, 2000], got 5000"),
        ("rate", float("nan"), "rate must be finite"),
        ("rate", True, "rate must be a float"),
        ("depth", 2.5, "depth must be an integer"),
        ("mode", "mpc", "mode must be one of lqr, pid, got 'mpc'"),
        ("poles", [0.5], "poles needs 2 values, got 1"),
        ("poles", [0.5, 1.5], "poles[1] must be in [0, 0.999]"),
        ("log", 1, "log must be true or false"),
        ("fallback", "Auto", "fallback must be 'auto' or a number in [0, 48], got 'Auto'"),
        ("fallback", 50.0, "fallback must be 'auto' or a number in [0, 48], got 50.0"),
        ("fallback", float("inf"), "fallback must be 'auto' or a number"),
        ("fallback", True, "fallback must be 'auto' or a number"),
        ("fallback", [8.0], "fallback must be 'auto' or a number"),
    ])
    def test_bad_values_are_refused_in_one_line_naming_the_parameter(self, name, value, words):
        with pytest.raises(ParameterValueError) as info:
            coerce(name, TABLE[name], value)
        assert words in str(info.value) and "\n" not in str(info.value)

    def test_strings_are_bounded_and_echoes_are_short(self):
        """A 10 MiB string (a careless ground_force_table) is refused, and the refusal
        quotes 80 characters of it, not 10 MiB."""
        spec = Param("", "a path")
        assert coerce("path", spec, "x" * MAX_STRING) == "x" * MAX_STRING
        huge = "y" * (10 * 1024 * 1024)
        with pytest.raises(ParameterValueError) as info:
            coerce("path", spec, huge)
        text = str(info.value)
        assert text.startswith("path has 10,485,760 characters, more than the 4096")
        assert len(text) < 300 and text.endswith("... (10,485,760 characters)")
        with pytest.raises(ParameterValueError) as info:  # any echo, e.g. a wrong choice
            coerce("mode", TABLE["mode"], "z" * 1000)
        assert len(str(info.value)) < 200
        assert quote("short") == "'short'" and len(quote(list(range(1000)))) < 120

    def test_an_auto_parameter_takes_auto_or_a_number(self):
        spec = TABLE["fallback"]
        assert coerce("fallback", spec, "auto") == "auto"
        assert coerce("fallback", spec, 8) == 8.0 and isinstance(coerce("fallback", spec, 8),
                                                                 float)
        with pytest.raises(ValueError, match="needs a range and the default 'auto'"):
            Param(8.5, "[V] fallback", (0.0, 48.0), auto=True)
        d = descriptor(spec)  # 'auto' is a string, 8.0 a double: rclpy checks a double's range
        assert d.dynamic_typing and d.floating_point_range[0].to_value == 48.0
        assert d.additional_constraints == "'auto' or a number in [0, 48]"

    def test_unknown_names_are_refused(self):
        with pytest.raises(ParameterValueError, match="unknown parameter.*speed"):
            resolve(TABLE, {"speed": 1.0})

    def test_a_table_that_contradicts_itself_fails_at_definition(self):
        with pytest.raises(ParameterValueError, match="default must be in"):
            Param(5.0, "[s] timeout", (0.0, 1.0))

    def test_descriptors_carry_the_ranges_rclpy_enforces(self):
        d = descriptor(TABLE["rate"])
        assert d.floating_point_range == [FloatingPointRange(from_value=1.0, to_value=2000.0,
                                                             step=0.0)]
        assert d.description == "[Hz] loop rate" and not d.read_only
        d = descriptor(TABLE["depth"])
        assert d.integer_range == [IntegerRange(from_value=1, to_value=1000, step=1)]
        assert descriptor(TABLE["mode"]).additional_constraints == "one of: lqr, pid"
        assert "every element in [0, 0.999]" in \
            descriptor(TABLE["poles"]).additional_constraints

    def test_merge_changes_is_all_or_nothing(self):
        current = resolve(TABLE, {})
        merged = merge_changes(TABLE, current, [Parameter("rate", value=50.0),
                                                Parameter("use_sim_time", value=True)])
        assert merged["rate"] == 50.0 and "use_sim_time" not in merged
        with pytest.raises(ParameterValueError, match="mode"):
            merge_changes(TABLE, current, [Parameter("rate", value=50.0),
                                           Parameter("mode", value="mpc")])
        assert current["rate"] == 100.0  # the caller's values are never touched


class TestStamps:
    @pytest.mark.parametrize("t_ns", [0, 1, 999_999_999, 1_000_000_000, 1_734_000_123_456_789])
    def test_stamp_round_trip_is_exact(self, t_ns):
        stamp = to_stamp(t_ns)
        assert 0 <= stamp.nanosec < 1_000_000_000
        assert stamp_ns(stamp) == t_ns


class TestDomains:
    def test_reservations_are_distinct_and_held(self):
        with reserve_domain(cool_down=0.0) as a, reserve_domain(cool_down=0.0) as b:
            assert a != b and 1 <= a <= 100 and 1 <= b <= 100
            # held as ament's domain_coordinator holds it: its port cannot be bound
            probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            with pytest.raises(OSError):
                probe.bind(("", 32768 + a))
            probe.close()

    def test_an_id_is_not_handed_out_again_while_it_cools_down(self):
        with reserve_domain(cool_down=60.0) as a:
            pass
        seen = []
        for _ in range(5):
            with reserve_domain(cool_down=0.0) as b:
                seen.append(b)
        assert a not in seen


class TestDiscoveryRange:
    """Discovery stays on this host whatever the shell inherited; EVIE_DISCOVERY_RANGE is the
    project's way to ask for more (README)."""

    def test_an_inherited_subnet_range_does_not_count(self, monkeypatch):
        monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")
        monkeypatch.delenv("EVIE_DISCOVERY_RANGE", raising=False)
        assert discovery_range() == "LOCALHOST"

    def test_the_project_variable_is_honoured(self, monkeypatch):
        monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        monkeypatch.setenv("EVIE_DISCOVERY_RANGE", "SUBNET")
        assert discovery_range() == "SUBNET"

    @pytest.mark.parametrize("evie, expected", [(None, "LOCALHOST"), ("SUBNET", "SUBNET")])
    def test_env_script_does_the_same(self, evie, expected):
        env = {k: v for k, v in os.environ.items() if k != "EVIE_DISCOVERY_RANGE"}
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
        if evie is not None:
            env["EVIE_DISCOVERY_RANGE"] = evie
        out = subprocess.run(
            ["bash", "-c", f"source {REPO / 'scripts' / 'env.sh'} >/dev/null 2>&1; "
                           "echo $ROS_AUTOMATIC_DISCOVERY_RANGE"],
            env=env, capture_output=True, text=True, timeout=60, check=True)
        assert out.stdout.strip() == expected


class TestDiagnostics:
    def test_one_status_with_values_in_order(self):
        arr = diagnostic_array("evie_observer", "sim", WARN, "waiting",
                               {"received": 3, "rate": 99.5}, to_stamp(2_500_000_000))
        (status,) = arr.status
        assert status.level == WARN and status.name == "evie_observer"
        assert [(kv.key, kv.value) for kv in status.values] == [("received", "3"),
                                                                ("rate", "99.5")]
        assert stamp_ns(arr.header.stamp) == 2_500_000_000


class TestFiles:
    def test_reads_a_small_text_file(self, tmp_path):
        f = tmp_path / "m.yaml"
        f.write_text("dt: 0.01\n")
        assert read_text_file(f, 1024, "model file") == "dt: 0.01\n"

    @pytest.mark.parametrize("kind, reason", [
        ("dir", "not a regular file"), ("fifo", "not a regular file"),
        ("big", "2,048 bytes, more than the 1,024"), ("binary", "UTF-8"),
        ("missing", "cannot read"),
    ])
    def test_refuses_before_reading(self, tmp_path, kind, reason):
        p = tmp_path / kind
        if kind == "dir":
            p.mkdir()
        elif kind == "fifo":
            os.mkfifo(p)
        elif kind == "big":
            p.write_text("x" * 2048)
        elif kind == "binary":
            p.write_bytes(b"\xff\xfe\x00")
        with pytest.raises(FileRefusedError) as info:
            read_text_file(p, 1024, "model file")
        msg = str(info.value)
        assert msg.startswith(f"model file {p}") and reason.lower() in msg.lower()


class TestDerivedFallback:
    def test_twenty_percent_of_thrust_below_the_limit_and_never_above_the_pump(self):
        from evie_ros_common.safety import derived_fallback, fallback_voltage_range

        film, escape = fallback_voltage_range(0.315, 2.43e-3)
        volts = derived_fallback(escape, 15.0)
        assert 2.43e-3 * volts**2 == pytest.approx(0.8 * 2.43e-3 * escape**2, rel=1e-12)
        assert film < volts < escape  # with docs/design.md's cushion and fountain
        assert derived_fallback(escape, 6.0) == 6.0
        assert derived_fallback(-float("inf"), 15.0) == 0.0  # no voltage is safe
        with pytest.raises(ValueError, match="margin"):
            derived_fallback(escape, 15.0, margin=1.0)

    @pytest.mark.parametrize("net_weight", [0.0875, 0.175, 0.315, 0.56, 5.0])
    def test_with_the_design_forces_it_rides_the_film_for_any_weight(self, net_weight):
        from evie_ros_common.safety import derived_fallback, fallback_voltage_range

        film, escape = fallback_voltage_range(net_weight, 2.43e-3)
        assert film < derived_fallback(escape, 1e3) < escape


class TestChildProcesses:
    def test_a_node_process_gets_the_security_variables_and_its_enclave(self, monkeypatch):
        from evie_ros_common.processes import SECURITY_ENV, child_env, enclave_args

        for i, name in enumerate(SECURITY_ENV):
            monkeypatch.setenv(name, f"value{i}")
        env = child_env(42)
        assert [env[n] for n in SECURITY_ENV] == ["value0", "value1", "value2"]
        assert env["ROS_DOMAIN_ID"] == "42" and env["EVIE_PARENT_PID"] == str(os.getpid())
        assert enclave_args("", "evie_sim") == ["--enclave", "/evie_sim"]
        assert enclave_args("/lab", "evie_sim") == ["--enclave", "/lab/evie_sim"]
        assert enclave_args("a/b/", "evie_observer") == ["--enclave", "/a/b/evie_observer"]
