"""The lifecycle rules of a managed node, without ROS (evie_ros_common.lifecycle)."""

from __future__ import annotations

from evie_ros_common import diagnostics
from evie_ros_common.lifecycle import ERROR_KEY, IGNORED_KEY, STATE_KEY, Lifecycle, ManagedState


class Machine:
    """A state machine's state, as a node's would hold it (rclpy's, on a node)."""

    def __init__(self) -> None:
        self.state = ManagedState.UNCONFIGURED

    def lifecycle(self, fixed=()) -> Lifecycle:
        return Lifecycle.with_fixed(lambda: self.state, fixed)


class TestInputs:
    def test_only_an_active_node_takes_inputs_the_rest_are_counted(self):
        m = Machine()
        lc = m.lifecycle()
        assert [lc.take() for _ in range(3)] == [False] * 3
        m.state = ManagedState.INACTIVE
        assert not lc.take() and lc.ignored == 4
        m.state = ManagedState.ACTIVE
        assert lc.take() and lc.take() and lc.ignored == 4
        m.state = ManagedState.FINALIZED
        assert not lc.take() and lc.ignored == 5

    def test_configured_means_inactive_or_active(self):
        m = Machine()
        lc = m.lifecycle()
        seen = {}
        for state in ManagedState:
            m.state = state
            seen[state] = (lc.configured, lc.active)
        assert seen.pop(ManagedState.INACTIVE) == (True, False)
        assert seen.pop(ManagedState.ACTIVE) == (True, True)
        assert set(seen.values()) == {(False, False)}  # the rest, transition states too
        assert ManagedState.CONFIGURING in seen and ManagedState.ERRORPROCESSING in seen

    def test_the_state_is_the_machines_never_a_copy(self):
        m = Machine()
        lc = m.lifecycle()
        m.state = ManagedState.ACTIVE  # the machine moves: the rules follow at once
        assert lc.state is ManagedState.ACTIVE and lc.take() and lc.values()[STATE_KEY] == "active"
        assert lc.values(ManagedState.INACTIVE)[STATE_KEY] == "inactive"  # a state to come


class TestParameters:
    def test_fixed_parameters_change_only_while_unconfigured(self):
        m = Machine()
        lc = m.lifecycle(["model_file", "input_depth"])
        assert lc.refusal(["model_file", "gain"]) is None
        m.state = ManagedState.INACTIVE
        reason = lc.refusal(["gain", "model_file"])
        assert reason.startswith("model_file can only change while the node is unconfigured")
        assert "it is inactive" in reason and "cleanup" in reason
        assert lc.refusal(["gain"]) is None  # not fixed: left to the node's own checks
        m.state = ManagedState.ACTIVE
        assert "input_depth, model_file" in lc.refusal(["input_depth", "model_file"])
        m.state = ManagedState.UNCONFIGURED
        assert lc.refusal(["model_file"]) is None


class TestDiagnostics:
    def test_a_failed_transition_is_one_line_until_the_next_success(self):
        m = Machine()
        lc = m.lifecycle()
        line = lc.failed("configure", "model file /x.yaml does not exist\nTraceback ...")
        assert line == "configure failed: model file /x.yaml does not exist"
        assert lc.state is ManagedState.UNCONFIGURED
        assert lc.summary(diagnostics.OK, "estimating") == (diagnostics.ERROR, line)
        assert lc.values() == {STATE_KEY: "unconfigured", ERROR_KEY: line, IGNORED_KEY: "0"}
        m.state = ManagedState.INACTIVE
        assert lc.error == line  # until a transition succeeds
        lc.succeeded()
        assert lc.error == "" and lc.values()[ERROR_KEY] == ""
        assert lc.failed("activate", "") == "activate failed: no reason given"

    def test_the_state_decides_the_message_except_while_active(self):
        m = Machine()
        lc = m.lifecycle()
        got = {}
        for state in ManagedState:
            m.state = state
            got[state] = lc.summary(diagnostics.OK, "estimating")
        assert got[ManagedState.ACTIVE] == (diagnostics.OK, "estimating")
        assert got[ManagedState.UNCONFIGURED] == (diagnostics.WARN,
                                           "unconfigured: waiting for configure")
        assert got[ManagedState.INACTIVE][0] == diagnostics.WARN
        assert got[ManagedState.INACTIVE][1].startswith("inactive")
        assert got[ManagedState.FINALIZED] == (diagnostics.WARN, "finalized: shut down")
        assert got[ManagedState.CONFIGURING] == (diagnostics.WARN, "configuring")
        assert lc.summary(diagnostics.OK, "estimating", ManagedState.ACTIVE) == (diagnostics.OK,
                                                                          "estimating")
