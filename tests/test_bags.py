"""Recording to MCAP and replaying bags with the real nodes (issue 4).

A small publisher in this file sends VerticalState, SimTruth and PumpCommand at a known rate
with known values (a NaN in one float field of each type). What is shown:

- the recorded bag decodes with two independent readers (mcap_ros2 and rosbags) to exactly
  the published values, NaN included, and its bytes equal rclpy's serialization;
- evie_bag's numpy arrays equal the published values;
- record -> replay -> record gives the same messages (byte for byte) and the same relative
  timing within the RELATIVE_TIMING_* tolerances;
- a recorder killed with SIGKILL during a 1 kHz run leaves a file from which every message
  of every closed chunk is read back, and at most the last second is lost;
- bad input: existing output refused, truncated / random / missing bags and unknown types
  give one clear line (never a traceback) and a non-zero exit where nothing can be done.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ament_index_python.packages import get_package_prefix
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402

from evie_bag import (  # noqa: E402
    BagError,
    BagReader,
    BagWriter,
    TopicNotFoundError,
    UnknownMessageTypeError,
    read_arrays,
)
from evie_bringup.bag_tools.record import Recorder  # noqa: E402
from evie_bringup.bag_tools.replay import Replayer  # noqa: E402
from evie_msgs.msg import PumpCommand, SimTruth, VerticalState  # noqa: E402

TYPES = {"/evie/state": VerticalState, "/evie/truth": SimTruth, "/evie/pump_cmd": PumpCommand}
NAN_AT = {"/evie/state": ("height", 7), "/evie/truth": ("ground_force", 11),
          "/evie/pump_cmd": ("voltage", 5)}
RATE_HZ = 200.0
COUNT = 100
#: record -> replay -> record: a message's time since its bag's first message, bag B against
#: bag A [s]: median difference <= 5 ms, 99 % of messages within 25 ms, none beyond 50 ms.
#: Measured on the shared 2-core machine (replay in this process, recorder in its own):
#: median 0.04 to 0.1 ms and maximum 5 to 8 ms when the machine was quiet; median up to
#: 2 ms and maximum 15 ms at a load average of 4 (other sessions' tests), which the
#: tolerances must survive.
RELATIVE_TIMING_MEDIAN_TOL = 0.005
RELATIVE_TIMING_P99_TOL = 0.025
RELATIVE_TIMING_MAX_TOL = 0.050


def _float_fields(cls: type) -> list[str]:
    return [n for n, t in cls.get_fields_and_field_types().items() if t == "double"]


def known_message(topic: str, k: int) -> object:
    """Message k of a topic: stamp 1000 s + k / RATE_HZ, field j = (j + 1) * 0.001 * k + j."""
    msg = TYPES[topic]()
    stamp_ns = 1_000_000_000_000 + int(k * 1e9 / RATE_HZ)
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = "plate"
    nan_field, nan_k = NAN_AT[topic]
    for j, name in enumerate(_float_fields(TYPES[topic])):
        value = math.nan if (name, k) == (nan_field, nan_k) else (j + 1) * 0.001 * k + j
        setattr(msg, name, value)
    return msg


class KnownPublisher(Node):
    """Publishes message k of every topic at k / rate after start(), COUNT messages each."""

    def __init__(self, count: int = COUNT, rate_hz: float = RATE_HZ, **kwargs) -> None:
        super().__init__("bag_test_publisher", **kwargs)
        self.count, self.period = count, 1.0 / rate_hz
        self.pubs = {t: self.create_publisher(c, t, 100) for t, c in TYPES.items()}
        self.sent: dict[str, list[object]] = {t: [] for t in TYPES}
        self.timer = None

    def start(self) -> None:
        self.timer = self.create_timer(self.period, self._tick)

    def _tick(self) -> None:
        k = len(self.sent["/evie/state"])
        if k >= self.count:
            self.timer.cancel()
            return
        for topic, pub in self.pubs.items():
            msg = known_message(topic, k)
            pub.publish(msg)
            self.sent[topic].append(msg)

    @property
    def done(self) -> bool:
        return len(self.sent["/evie/state"]) >= self.count


def flat(obj: object, prefix: str = "") -> dict[str, object]:
    """Scalar leaves of an rclpy, mcap_ros2 or rosbags message, by dotted name."""
    if hasattr(obj, "get_fields_and_field_types"):
        names = list(obj.get_fields_and_field_types())
    elif hasattr(obj, "__dataclass_fields__"):
        # rosbags makes a type's constants fields too; ROS 2 spells constants in upper case
        names = [n for n in obj.__dataclass_fields__
                 if not n.startswith("__") and not n.isupper()]
    else:
        names = list(obj.__slots__)
    out: dict[str, object] = {}
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool | int | float | str):
            out[prefix + name] = value
        else:
            out.update(flat(value, prefix + name + "."))
    return out


def assert_same_values(expected: list[dict], got: list[dict], what: str) -> None:
    assert len(got) == len(expected), what
    assert got and set(got[0]) == set(expected[0]), what
    for name in expected[0]:
        np.testing.assert_array_equal(  # NaN equals NaN here
            [g[name] for g in got], [e[name] for e in expected], err_msg=f"{what}: {name}"
        )


@pytest.fixture
def executor(ros_context):
    ex = EventsExecutor(context=ros_context)
    yield ex
    ex.shutdown()


def record_known(tmp_path: Path, ros_context, spin_until, name: str = "a.mcap"):
    """Record the known publisher's run with an in-process Recorder; returns (path, sent).

    The nodes get their own executor, shut down at the end: rclpy's EventsExecutor keeps a
    removed node's subscriptions matched until it is shut down, which would fool later
    subscription counts.
    """
    path = tmp_path / name
    publisher = KnownPublisher(context=ros_context)
    recorder = Recorder(str(path), list(TYPES), context=ros_context)
    executor = EventsExecutor(context=ros_context)
    executor.add_node(publisher)
    executor.add_node(recorder)
    try:
        assert spin_until(executor, lambda: (recorder.discover() or True)
                          and set(recorder.recording) == set(TYPES), 10.0)
        assert spin_until(executor, lambda: all(
            p.get_subscription_count() >= 1 for p in publisher.pubs.values()), 10.0)
        publisher.start()
        assert spin_until(executor, lambda: publisher.done, 10.0)
        assert spin_until(executor, lambda: recorder.messages >= 3 * COUNT, 5.0)
        summary = recorder.close()
    finally:
        executor.shutdown()
        publisher.destroy_node()
        recorder.destroy_node()
    assert summary.complete and summary.messages == 3 * COUNT
    return path, publisher.sent


@pytest.fixture
def recorded(tmp_path, ros_context, spin_until):
    return record_known(tmp_path, ros_context, spin_until)


class TestRecord:
    @pytest.mark.filterwarnings("ignore::DeprecationWarning:mcap_ros2")
    def test_two_independent_readers_give_the_published_values(self, recorded):
        from mcap_ros2.reader import read_ros2_messages
        from rosbags.highlevel import AnyReader

        path, sent = recorded
        expected = {t: [flat(m) for m in msgs] for t, msgs in sent.items()}
        by_mcap: dict[str, list[dict]] = {t: [] for t in TYPES}
        raw_mcap: dict[str, list[bytes]] = {t: [] for t in TYPES}
        for m in read_ros2_messages(str(path)):
            assert m.schema.encoding == "ros2msg" and m.channel.message_encoding == "cdr"
            by_mcap[m.channel.topic].append(flat(m.ros_msg))
        by_rosbags: dict[str, list[dict]] = {t: [] for t in TYPES}
        with AnyReader([path]) as reader:
            assert {c.topic: c.msgtype for c in reader.connections} == {
                t: f"evie_msgs/msg/{c.__name__}" for t, c in TYPES.items()}
            store = reader.typestore

            def canonical(data: bytes, msgtype: str) -> bytes:
                # rosbags re-serialises with zeroed CDR alignment padding, which rclpy's
                # serializer and the publishing middleware leave uninitialised
                return bytes(store.serialize_cdr(store.deserialize_cdr(data, msgtype), msgtype))

            for conn, _, data in reader.messages():
                by_rosbags[conn.topic].append(flat(reader.deserialize(data, conn.msgtype)))
                raw_mcap[conn.topic].append(canonical(bytes(data), conn.msgtype))
        for topic in TYPES:
            assert_same_values(expected[topic], by_mcap[topic], f"mcap_ros2 {topic}")
            assert_same_values(expected[topic], by_rosbags[topic], f"rosbags {topic}")
            # byte for byte the content rclpy serialises, padding aside
            msgtype = f"evie_msgs/msg/{TYPES[topic].__name__}"
            assert raw_mcap[topic] == [
                canonical(serialize_message(m), msgtype) for m in sent[topic]]
            field, k = NAN_AT[topic]
            assert math.isnan(by_mcap[topic][k][field]) and math.isnan(by_rosbags[topic][k][field])

    def test_reader_arrays_equal_published_values(self, recorded):
        path, sent = recorded
        arrays = read_arrays(path)
        assert arrays.complete
        for topic, msgs in sent.items():
            got = arrays[topic]
            assert len(got) == COUNT
            for name in _float_fields(TYPES[topic]):
                np.testing.assert_array_equal(got[name], [getattr(m, name) for m in msgs])
            np.testing.assert_array_equal(
                got.stamp_ns, 1_000_000_000_000 + (np.arange(COUNT) * 1e9 / RATE_HZ).astype(int))
            assert np.all(np.diff(got.log_time_ns) > 0)
        assert np.isnan(arrays["/evie/state"]["height"][7])

    def test_bag_metadata(self, recorded):
        path, _ = recorded
        reader = BagReader(path)
        report = reader.scan()
        assert report.ok and reader.profile == "ros2"
        state = reader.channels["/evie/state"]
        assert state.type_hash.startswith("RIHS01_")
        (qos,) = state.offered_qos
        assert (qos.reliability, qos.durability) == ("reliable", "volatile")
        assert "serialized_metadata" in reader.metadata["rosbag2"]


class TestReplay:
    def _record_replay(self, tmp_path, ros_context, executor, spin_until, source: Path,
                       record_topics: list[str], **replay_args):
        """Replay ``source`` (in this process) into a ``record`` process; bag B's path.

        The recorder runs in its own process, as in use, so that its receive times are not
        disturbed by this process's executor; its /diagnostics say when it has everything.
        """
        path = tmp_path / "b.mcap"
        written = [0]
        subscribed: set[str] = set()  # the topics the recorder process says it records

        def on_diagnostics(msg: DiagnosticArray) -> None:
            for status in msg.status:
                for value in status.values:
                    if value.key == "messages":
                        written[0] = max(written[0], int(value.value))
                    elif value.key.startswith("count "):
                        subscribed.add(value.key.removeprefix("count "))

        listener = Node("diagnostics_listener", context=ros_context)
        listener.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
        executor.add_node(listener)
        recorder = subprocess.Popen(_executable("record") + ["-o", str(path), "--quiet",
                                                             *record_topics],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    env=_env(ros_context))
        replayer = Replayer(str(source), context=ros_context, **replay_args)
        try:
            assert replayer.wait_for_subscribers(1, 30.0), "recorder did not subscribe"
            # the replayer's count can be another subscription's, and a match is seen by the
            # writer before the reader: the recorder's own word, then a moment
            want = set(record_topics) if record_topics else set(TYPES)
            assert spin_until(executor, lambda: want <= subscribed, 30.0), subscribed
            spin_until(executor, lambda: False, 0.3)
            summary = replayer.play()
            # then stop it; a shortfall shows up as a clear data mismatch in the caller
            spin_until(executor, lambda: written[0] >= summary.messages, 10.0)
            recorder.send_signal(signal.SIGINT)
            out, err = recorder.communicate(timeout=20)
            assert recorder.returncode == 0, err
        finally:
            if recorder.poll() is None:
                recorder.kill()
            executor.remove_node(listener)
            listener.destroy_node()
            replayer.destroy_node()
        return path, summary

    @pytest.mark.solo
    @pytest.mark.slow
    def test_record_replay_record_same_messages_and_timing(self, recorded, tmp_path,
                                                           ros_context, executor, spin_until):
        source, _ = recorded
        path, summary = self._record_replay(tmp_path, ros_context, executor, spin_until,
                                            source, list(TYPES))
        assert summary.messages == 3 * COUNT and not summary.stopped
        a = list(BagReader(source).messages())
        b = list(BagReader(path).messages())
        counts = {t: (sum(m.topic == t for m in a), sum(m.topic == t for m in b)) for t in TYPES}
        for topic in TYPES:
            assert [m.data for m in b if m.topic == topic] == [
                m.data for m in a if m.topic == topic], f"messages (A, B): {counts}"
        # relative timing of every message, against the first message of its bag
        ta = {(m.topic, m.data): m.log_time_ns - a[0].log_time_ns for m in a}
        tb = {(m.topic, m.data): m.log_time_ns - b[0].log_time_ns for m in b}
        err = np.abs(np.array([tb[k] - ta[k] for k in ta])) * 1e-9
        ms = f"median {np.median(err) * 1e3:.2f} ms, p99 {np.percentile(err, 99) * 1e3:.2f} ms, "
        ms += f"max {err.max() * 1e3:.2f} ms"
        assert np.median(err) <= RELATIVE_TIMING_MEDIAN_TOL, ms
        assert np.percentile(err, 99) <= RELATIVE_TIMING_P99_TOL, ms
        assert err.max() <= RELATIVE_TIMING_MAX_TOL, ms

    @pytest.mark.solo
    @pytest.mark.slow
    def test_rate_zero_remap_and_start(self, recorded, tmp_path, ros_context, executor,
                                       spin_until):
        source, sent = recorded
        path, summary = self._record_replay(
            tmp_path, ros_context, executor, spin_until, source, ["/replayed/state"],
            rate=0.0, topics=["/evie/state"], start=0.25, remap={"/evie/state": "/replayed/state"})
        times = read_arrays(source, ["/evie/state"])["/evie/state"].log_time_ns
        first = int(np.searchsorted(times, times[0] + 250_000_000))  # first one kept
        got = read_arrays(path)["/replayed/state"]
        np.testing.assert_array_equal(
            got["velocity"], [m.velocity for m in sent["/evie/state"][first:]])
        assert summary.wall_s < 0.5 * (times[-1] - times[first]) * 1e-9  # faster than recorded

    def test_clock_from_bag(self, recorded, ros_context, executor, spin_until):
        source, _ = recorded
        clocks: list[int] = []
        node = Node("clock_listener", context=ros_context)
        node.create_subscription(
            Clock, "/clock", lambda m: clocks.append(m.clock.sec * 10**9 + m.clock.nanosec), 100)
        executor.add_node(node)
        replayer = Replayer(str(source), context=ros_context, clock=100.0,
                            topics=["/evie/pump_cmd"])
        scan = replayer.scan
        try:
            assert replayer.wait_for_subscribers(0, 1.0)
            assert spin_until(executor, lambda: node.count_publishers("/clock") >= 1, 5.0)
            replayer.start()
            assert spin_until(executor, lambda: replayer.wait(0) is not None, 10.0)
            assert spin_until(executor, lambda: len(clocks) >= 40, 5.0)
        finally:
            executor.remove_node(node)
            node.destroy_node()
            replayer.destroy_node()
        assert np.all(np.diff(clocks) >= 0)
        assert scan.start_ns <= clocks[0] and clocks[-1] <= scan.end_ns

    @pytest.mark.solo
    def test_rate_scales_recorded_timing(self, recorded, ros_context):
        source, _ = recorded
        replayer = Replayer(str(source), context=ros_context, rate=4.0)
        try:
            summary = replayer.play()
        finally:
            replayer.destroy_node()
        assert summary.messages == 3 * COUNT
        span = (COUNT - 1) / RATE_HZ  # the bag's span, about 0.5 s
        assert summary.bag_span_s == pytest.approx(span, abs=0.05)
        # a quarter of the span: never early; late by what a loaded machine adds
        assert summary.bag_span_s / 4.0 - 0.01 <= summary.wall_s <= summary.bag_span_s / 4.0 + 0.08

    def test_loop(self, recorded, ros_context):
        source, _ = recorded
        replayer = Replayer(str(source), context=ros_context, rate=0.0, loop=True)
        try:
            replayer.start()
            deadline = time.monotonic() + 10.0
            while replayer.summary is None or replayer.summary.passes < 3:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            replayer.stop()
            summary = replayer.wait(5.0)
        finally:
            replayer.destroy_node()
        assert summary.passes >= 3
        assert summary.counts["/evie/state"] >= 3 * COUNT


class TestSimulator:
    @pytest.mark.solo
    @pytest.mark.filterwarnings("ignore::DeprecationWarning:mcap_ros2")
    def test_recorded_simulator_decodes_to_published_values(self, tmp_path, ros_context,
                                                            executor, spin_until):
        """The running simulator (realtime, 200 Hz) recorded on sim time, read back twice."""
        from mcap_ros2.reader import read_ros2_messages
        from rclpy.parameter import Parameter
        from rosbags.highlevel import AnyReader

        from evie_sim_node import sim_node
        path = tmp_path / "sim.mcap"
        recorder = Recorder(str(path), context=ros_context,
                            parameter_overrides=[Parameter("use_sim_time", value=True)])
        heard: dict[str, dict[int, dict]] = {"/evie/state": {}, "/evie/truth": {}}
        listener = Node("sim_listener", context=ros_context)
        for topic, cls in (("/evie/state", VerticalState), ("/evie/truth", SimTruth)):
            listener.create_subscription(cls, topic, lambda m, t=topic: heard[t].__setitem__(
                m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, flat(m)), 1000)
        executor.add_node(recorder)
        executor.add_node(listener)
        sim = None
        try:
            sim = sim_node.SimNode(context=ros_context, parameter_overrides=[
                Parameter("rate_hz", value=200.0)])
            executor.add_node(sim)
            wanted = {"/evie/state", "/evie/truth", "/clock"}
            assert spin_until(executor, lambda: wanted <= set(recorder.recording), 10.0)
            assert spin_until(executor, lambda: recorder.counts()["/evie/truth"] >= 200, 15.0)
            summary = recorder.close()
        finally:
            for node in (sim, listener, recorder):
                if node is not None:
                    executor.remove_node(node)
                    node.destroy_node()
        assert summary.complete
        decoded: dict[str, list[tuple[int, dict]]] = {t: [] for t in heard}
        for m in read_ros2_messages(str(path), topics=list(heard)):
            stamp = m.ros_msg.header.stamp.sec * 10**9 + m.ros_msg.header.stamp.nanosec
            decoded[m.channel.topic].append((stamp, flat(m.ros_msg)))
            if m.channel.topic == "/evie/truth":  # log time is sim time, not wall time
                assert 0 <= m.log_time_ns - stamp <= 50_000_000
        with AnyReader([path]) as reader:
            conns = [c for c in reader.connections if c.topic in heard]
            by_rosbags = [flat(reader.deserialize(d, c.msgtype))
                          for c, _, d in reader.messages(connections=conns)]
        for topic in heard:
            assert len(decoded[topic]) >= 100
            common = [(stamp, v) for stamp, v in decoded[topic] if stamp in heard[topic]]
            assert len(common) >= 0.9 * len(decoded[topic])
            assert_same_values([heard[topic][s] for s, _ in common], [v for _, v in common],
                               f"sim {topic}")
        # the second reader agrees with the first on every message (repr: NaN-safe, exact)
        assert sorted(map(repr, by_rosbags)) == sorted(
            repr(v) for t in heard for _, v in decoded[t])


class TestBadInput:
    def test_unknown_type_is_named(self, tmp_path, ros_context):
        path = tmp_path / "foreign.mcap"
        with BagWriter(path) as w:
            w.add_topic("/thing", "foreign_msgs/msg/Thing", definition="float64 x\n",
                        type_hash="")
            w.write("/thing", b"\x00\x01\x00\x00" + bytes(8), 1)
        with pytest.raises(UnknownMessageTypeError, match="'foreign_msgs/msg/Thing'.*/thing"):
            Replayer(str(path), topics=["/thing"], context=ros_context)
        with pytest.raises(BagError, match="nothing to replay.*foreign_msgs"):
            Replayer(str(path), context=ros_context)
        # analysis does not need the package: the bag carries the definition
        assert read_arrays(path)["/thing"]["x"].tolist() == [0.0]

    def test_missing_topic(self, recorded, ros_context):
        source, _ = recorded
        with pytest.raises(TopicNotFoundError, match="/evie/nope not in"):
            Replayer(str(source), topics=["/evie/nope"], context=ros_context)

    def test_truncated_bag_replays_what_is_recoverable(self, recorded, tmp_path, ros_context):
        source, _ = recorded
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(source.read_bytes()[: source.stat().st_size // 2])
        replayer = Replayer(str(cut), context=ros_context, rate=0.0)
        try:
            summary = replayer.play()
        finally:
            replayer.destroy_node()
        assert not summary.report.complete
        assert summary.messages == summary.report.messages
        assert "incomplete" in summary.report.line()


def _env(context) -> dict[str, str]:
    """The environment for a subprocess that must talk to ``context``'s nodes (its domain)."""
    return dict(os.environ, ROS_DOMAIN_ID=str(context.get_domain_id()))


def _executable(name: str) -> list[str]:
    return [sys.executable, os.path.join(get_package_prefix("evie_bringup"), "lib",
                                         "evie_bringup", name)]


def _one_clear_line(stderr: str) -> None:
    lines = [line for line in stderr.splitlines() if line.strip() and "[INFO]" not in line]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr


class TestCommandLine:
    def test_replay_bad_files_fail_with_one_line(self, tmp_path):
        random_bytes = tmp_path / "random.mcap"
        random_bytes.write_bytes(np.random.default_rng(1).bytes(4096))
        for path, text in ((random_bytes, "not an MCAP file"),
                           (tmp_path / "missing.mcap", "does not exist")):
            run = subprocess.run(_executable("replay") + [str(path), "--quiet"],
                                 capture_output=True, text=True, timeout=60)
            assert run.returncode == 1
            _one_clear_line(run.stderr)
            assert text in run.stderr

    def test_record_refuses_existing_output(self, tmp_path):
        path = tmp_path / "exists.mcap"
        path.write_bytes(b"precious")
        run = subprocess.run(_executable("record") + ["-o", str(path), "--quiet"],
                             capture_output=True, text=True, timeout=60)
        assert run.returncode == 1
        _one_clear_line(run.stderr)
        assert "exists" in run.stderr and "--overwrite" in run.stderr
        assert path.read_bytes() == b"precious"

    @pytest.mark.solo
    @pytest.mark.slow
    def test_sigterm_closes_cleanly_and_sigkill_keeps_closed_chunks(
            self, tmp_path, ros_context, executor, spin_until):
        """One 1 kHz publisher; a recorder stopped by SIGTERM, another killed by SIGKILL."""
        node = Node("kilohertz", context=ros_context)
        pub = node.create_publisher(VerticalState, "/evie/state", 1000)
        sent = [0]

        def tick() -> None:
            msg = VerticalState()
            msg.height = float(sent[0])
            pub.publish(msg)
            sent[0] += 1

        executor.add_node(node)
        procs = {}
        try:
            for name in ("term", "kill"):
                procs[name] = subprocess.Popen(
                    _executable("record") + ["-o", str(tmp_path / f"{name}.mcap"),
                                             "/evie/state", "--quiet"],
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                    env=_env(ros_context))
            assert spin_until(executor, lambda: pub.get_subscription_count() >= 2, 30.0)
            node.create_timer(0.001, tick)
            assert spin_until(executor, lambda: sent[0] >= 2500, 15.0)
            procs["kill"].send_signal(signal.SIGKILL)
            at_kill = sent[0]
            procs["term"].send_signal(signal.SIGTERM)
            out, err = procs["term"].communicate(timeout=20)
            procs["kill"].wait(timeout=20)
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
            executor.remove_node(node)
            node.destroy_node()
        assert procs["term"].returncode == 0, err
        assert "complete" in out and "/evie/state" in out

        term = BagReader(tmp_path / "term.mcap")
        heights = [deserialize_message(m.data, VerticalState).height for m in term.messages()]
        assert term.report.ok
        assert heights == list(np.arange(heights[0], heights[0] + len(heights)))  # no gap

        killed = BagReader(tmp_path / "kill.mcap")
        got = [deserialize_message(m.data, VerticalState).height for m in killed.messages()]
        report = killed.report
        assert not report.complete and report.bad_chunks == 0 and report.chunks >= 2
        assert got == list(np.arange(got[0], got[0] + len(got)))  # a gap-free run
        assert got[-1] >= at_kill - 1000  # at most the last second (1000 messages) lost
        # an independent count: mcap's own stream reader, up to where the file breaks
        assert len(got) == _mcap_stream_count(tmp_path / "kill.mcap")


    @pytest.mark.slow
    def test_a_stopped_recorder_leaves_a_bag_both_readers_read_whole(
            self, tmp_path, ros_context, executor, spin_until):
        """SIGINT to recorders in the middle of a 1 kHz stream, twelve times: each bag is
        complete, holds no zero-length record, and rosbags and mcap read every message of
        it (1 stop in 14 left a zero-length record in the last chunk, which rosbags refused
        and mcap dropped with the rest of the chunk)."""
        from rosbags.highlevel import AnyReader

        node = Node("kilohertz", context=ros_context)
        pub = node.create_publisher(VerticalState, "/evie/state", 1000)
        node.create_timer(0.001, lambda: pub.publish(VerticalState(height=1.0)))
        recorded: dict[str, int] = {}

        def on_diagnostics(msg: DiagnosticArray) -> None:
            for st in msg.status:
                values = {kv.key: kv.value for kv in st.values}
                if "messages" in values and "file" in values:
                    recorded[values["file"]] = int(values["messages"])

        node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 100)
        executor.add_node(node)
        try:
            for run in range(12):
                path = tmp_path / f"stop{run}.mcap"
                rec = subprocess.Popen(
                    _executable("record") + ["-o", str(path), "/evie/state", "--quiet"],
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                    env=_env(ros_context))
                try:
                    # recording for real (its diagnostics count messages), then stopped at a
                    # different point of a chunk each time
                    assert spin_until(executor, lambda p=str(path): recorded.get(p, 0) > 0,
                                      30.0)
                    spin_until(executor, lambda: False, 0.05 * run)
                    rec.send_signal(signal.SIGINT)
                    _, err = rec.communicate(timeout=20)
                finally:
                    if rec.poll() is None:
                        rec.kill()
                assert rec.returncode == 0, err
                with BagReader(path) as reader:
                    datas = [m.data for m in reader.messages()]
                    assert reader.report.complete and reader.report.ok, run
                assert datas and min(len(d) for d in datas) >= 4, run
                with AnyReader([path]) as other:
                    assert sum(1 for _ in other.messages()) == len(datas), run
                assert _mcap_stream_count(path) == len(datas), run
                spin_until(executor, lambda: pub.get_subscription_count() == 0, 10.0)
        finally:
            executor.remove_node(node)
            node.destroy_node()


def _mcap_stream_count(path: Path) -> int:
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    n = 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                n += isinstance(record, Message)
        except Exception:  # noqa: BLE001  the cut chunk fails in mcap or in its codec
            pass
    return n
