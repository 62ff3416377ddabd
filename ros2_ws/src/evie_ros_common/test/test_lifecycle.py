"""The lifecycle rules of a managed node, without ROS (evie_ros_common.lifecycle)."""

from __future__ import annotations

from evie_ros_common import diagnostics
from evie_ros_common.lifecycle import ERROR_KEY, IGNORED_KEY, STATE_KEY, Lifecycle, State


class TestInputs:
    def test_only_an_active_node_takes_inputs_the_rest_are_counted(self):
        lc = Lifecycle()
        assert [lc.take() for _ in range(3)] == [False] * 3
        lc.entered(State.INACTIVE)
        assert not lc.take() and lc.ignored == 4
        lc.entered(State.ACTIVE)
        assert lc.take() and lc.take() and lc.ignored == 4
        lc.entered(State.FINALIZED)
        assert not lc.take() and lc.ignored == 5

    def test_configured_means_inactive_or_active(self):
        lc = Lifecycle()
        seen = {}
        for state in State:
            lc.entered(state)
            seen[state] = (lc.configured, lc.active)
        assert seen == {State.UNCONFIGURED: (False, False), State.INACTIVE: (True, False),
                        State.ACTIVE: (True, True), State.FINALIZED: (False, False)}


class TestParameters:
    def test_fixed_parameters_change_only_while_unconfigured(self):
        lc = Lifecycle.with_fixed(["model_file", "input_depth"])
        assert lc.refusal(["model_file", "gain"]) is None
        lc.entered(State.INACTIVE)
        reason = lc.refusal(["gain", "model_file"])
        assert reason.startswith("model_file can only change while the node is unconfigured")
        assert "it is inactive" in reason and "cleanup" in reason
        assert lc.refusal(["gain"]) is None  # not fixed: left to the node's own checks
        lc.entered(State.ACTIVE)
        assert "input_depth, model_file" in lc.refusal(["input_depth", "model_file"])
        lc.entered(State.UNCONFIGURED)
        assert lc.refusal(["model_file"]) is None


class TestDiagnostics:
    def test_a_failed_transition_is_one_line_until_the_next_success(self):
        lc = Lifecycle()
        line = lc.failed("configure", "model file /x.yaml does not exist\nTraceback ...")
        assert line == "configure failed: model file /x.yaml does not exist"
        assert lc.state is State.UNCONFIGURED
        assert lc.summary(diagnostics.OK, "estimating") == (diagnostics.ERROR, line)
        assert lc.values() == {STATE_KEY: "unconfigured", ERROR_KEY: line, IGNORED_KEY: "0"}
        lc.entered(State.INACTIVE)
        assert lc.error == "" and lc.values()[ERROR_KEY] == ""
        assert lc.failed("activate", "") == "activate failed: no reason given"

    def test_the_state_decides_the_message_except_while_active(self):
        lc = Lifecycle()
        got = {}
        for state in State:
            lc.entered(state)
            got[state] = lc.summary(diagnostics.OK, "estimating")
        assert got[State.ACTIVE] == (diagnostics.OK, "estimating")
        assert got[State.UNCONFIGURED] == (diagnostics.WARN,
                                           "unconfigured: waiting for configure")
        assert got[State.INACTIVE][0] == diagnostics.WARN
        assert got[State.INACTIVE][1].startswith("inactive")
        assert got[State.FINALIZED] == (diagnostics.WARN, "finalized: shut down")
