"""Benchmark of recording and replaying bags (issue 4).

1. Record: 5 topics (VerticalState, SimTruth, GroundEffectEstimate, PumpCommand, Clock) at
   1 kHz each for ``--seconds`` (default 60), published by this process on absolute 1 ms
   deadlines and recorded by the installed ``record`` executable in its own process, as in
   use. Loss is counted per topic (every message carries its index in its stamp, so the
   bag must hold exactly indices 0..N-1) and the recorder's CPU time is reported.
2. Replay: the recorded bag (small messages, 50 to 130 bytes) from the Replayer class in
   this process: ``--rate 0`` without a subscriber and into a ``record`` process (publish
   never blocks, so a slower subscriber loses what overflows its queue), and ``--rate 4``
   (20,000 msg/s) into a ``record`` process, to show what a recorder takes without loss.
3. Size: bytes per minute of the same messages written with zstd, lz4 and no compression
   (chunks closed every 0.5 s of recorded time, as the recorder does live).
4. Reading: the files of 3 read by evie_bag's reader (MCAP records parsed by the mcap
   library) against the hand-written parser it replaced (evie_bag as of commit
   ``OLD_READER_COMMIT``, checked out from git into a temporary directory for the run), in the
   same process, interleaved, best CPU time of ``READ_REPEATS``: a raw pass over each file
   (``BagReader.messages``, what replay does) and ``read_arrays`` of every topic of the zstd
   one (decoding, what identify and report do). The ratio is old time / new time (above 1:
   the new reader is faster).

Run: python benchmarks/bench_bags.py [--seconds 60]
     python benchmarks/bench_bags.py --read BAG.mcap [BAG.mcap ...]   (section 4 alone)
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np

from evie_ros_common.processes import reserve_domain

#: The last commit whose evie_bag parsed MCAP by hand (struct, zlib, mmap).
OLD_READER_COMMIT = "8e4cb951dc381ef20606330b49070288a84e193d"
#: Passes per reader and file in section 4; the best one counts (the machine is shared).
READ_REPEATS = 6

TOPICS = {
    "/evie/state": "VerticalState",
    "/evie/truth": "SimTruth",
    "/evie/estimate": "GroundEffectEstimate",
    "/evie/pump_cmd": "PumpCommand",
    "/clock": "Clock",
}


def _record_cmd(path: Path, topics: list[str]) -> list[str]:
    from ament_index_python.packages import get_package_prefix

    exe = os.path.join(get_package_prefix("evie_bringup"), "lib", "evie_bringup", "record")
    return [sys.executable, exe, "-o", str(path), "--quiet", *topics]


def _messages(k: int, rng: np.random.Generator) -> dict[str, object]:
    """Message k of each topic: plausible signals (for honest compression), index in stamp."""
    from rosgraph_msgs.msg import Clock

    from evie_msgs.msg import GroundEffectEstimate, PumpCommand, SimTruth, VerticalState

    sec, nsec = divmod(k * 1_000_000, 1_000_000_000)
    t = k * 1e-3
    h = 2.5e-3 + 1e-3 * math.sin(2 * math.pi * 0.5 * t)
    w = 1e-3 * math.pi * math.cos(2 * math.pi * 0.5 * t)
    state = VerticalState(height=h + 5e-5 * rng.standard_normal(),
                          velocity=w + 2e-3 * rng.standard_normal(),
                          height_variance=2.5e-9, velocity_variance=4e-6)
    truth = SimTruth(height=h, velocity=w, ground_force=0.35 * math.exp(-h / 2.5e-3),
                     drag_force=-11.3 * abs(w) * w, jet_force=0.35, external_force=0.0,
                     contact_force=0.0, net_weight=0.315, pump_voltage=12.0)
    estimate = GroundEffectEstimate(status=0, height=h, velocity=w,
                                    ground_force=truth.ground_force + 1e-3 * rng.standard_normal(),
                                    drag_force=truth.drag_force, innovation_height=1e-5,
                                    innovation_velocity=1e-4)
    pump = PumpCommand(voltage=12.0 + 0.5 * math.sin(t))
    out = {"/evie/state": state, "/evie/truth": truth, "/evie/estimate": estimate,
           "/evie/pump_cmd": pump}
    for msg in out.values():
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
    clock = Clock()
    clock.clock.sec, clock.clock.nanosec = sec, nsec
    out["/clock"] = clock
    return out


def _wait_subscribed(pubs, count: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not all(p.get_subscription_count() >= count for p in pubs):
        if time.monotonic() > deadline:
            raise SystemExit("bench_bags: the recorder did not subscribe in time")
        time.sleep(0.02)


def bench_record(workdir: Path, seconds: float) -> tuple[Path, dict]:
    """Publish 5 topics at 1 kHz into a record process; returns the bag and figures."""
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile
    from rosgraph_msgs.msg import Clock

    from evie_msgs.msg import GroundEffectEstimate, PumpCommand, SimTruth, VerticalState

    types = {"VerticalState": VerticalState, "SimTruth": SimTruth,
             "GroundEffectEstimate": GroundEffectEstimate, "PumpCommand": PumpCommand,
             "Clock": Clock}
    bag = workdir / "record.mcap"
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = Node("bench_publisher", context=ctx)
    qos = QoSProfile(depth=1000)
    pubs = {t: node.create_publisher(types[n], t, qos) for t, n in TOPICS.items()}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.Popen(_record_cmd(bag, list(TOPICS)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        _wait_subscribed(pubs.values(), 1, 60.0)
        rng = np.random.default_rng(7)
        n = int(round(seconds * 1000))
        late = 0
        t0 = time.monotonic() + 0.05
        for k in range(n):
            due = t0 + k * 1e-3
            now = time.monotonic()
            if now < due:
                time.sleep(due - now)
            elif now - due > 5e-3:
                late += 1
            for topic, msg in _messages(k, rng).items():
                pubs[topic].publish(msg)
        publish_s = time.monotonic() - t0
        time.sleep(1.0)  # let the recorder drain its queues before the clean stop
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"bench_bags: record failed ({proc.returncode}): {err.strip()}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return bag, {"published": n, "publish_s": publish_s, "late_ticks": late,
                 "recorder_cpu_s": cpu, "recorder_out": out}


def check_loss(bag: Path, published: int) -> dict[str, tuple[int, int, bool]]:
    """Per topic: (messages in the bag, lost, indices exactly 0..N-1 in order)."""
    from evie_bag import read_arrays

    arrays = read_arrays(bag, list(TOPICS))
    out = {}
    for topic, data in arrays.items():
        if topic == "/clock":
            sec, nsec = data["clock.sec"], data["clock.nanosec"]
        else:
            sec, nsec = data["header.stamp.sec"], data["header.stamp.nanosec"]
        index = (sec.astype(np.int64) * 1_000_000_000 + nsec) // 1_000_000
        exact = bool(len(index) == published and np.array_equal(index, np.arange(published)))
        out[topic] = (len(data), published - len(data), exact)
    return out


def bench_replay(bag: Path, workdir: Path) -> dict[str, tuple[int, float, int | None]]:
    """Replay rates: {case: (messages, msg/s, received by a recorder or None)}."""
    import rclpy

    from evie_bag import BagReader
    from evie_bringup.bag_tools.replay import Replayer

    results = {}
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        replayer = Replayer(str(bag), context=ctx, rate=0.0)
        summary = replayer.play()
        replayer.destroy_node()
        results["--rate 0, no subscriber"] = (summary.messages, summary.rate_msgs, None)

        for rate in (0.0, 4.0):
            out_bag = workdir / f"replayed_{rate:g}.mcap"
            proc = subprocess.Popen(_record_cmd(out_bag, list(TOPICS)), stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
            try:
                replayer = Replayer(str(bag), context=ctx, rate=rate)
                _wait_subscribed(replayer._publishers_by_topic.values(), 1, 60.0)
                summary = replayer.play()
                replayer.destroy_node()
                time.sleep(2.0)  # let the recorder drain before stopping it
                proc.send_signal(signal.SIGINT)
                proc.communicate(timeout=60)
            finally:
                if proc.poll() is None:
                    proc.kill()
            received = sum(1 for _ in BagReader(out_bag).messages())
            results[f"--rate {rate:g} into a record process"] = (
                summary.messages, summary.rate_msgs, received)
    finally:
        rclpy.try_shutdown(context=ctx)
    return results


def bench_size(bag: Path, workdir: Path) -> dict[str, tuple[int, float]]:
    """{compression: (file bytes, bytes per minute of recording)} for the same messages."""
    from evie_bag import BagReader, BagWriter

    reader = BagReader(bag)
    reader.scan()
    messages = list(reader.messages(list(TOPICS)))
    span_min = (messages[-1].log_time_ns - messages[0].log_time_ns) * 1e-9 / 60.0
    out = {}
    for compression in ("none", "lz4", "zstd"):
        path = workdir / f"size_{compression}.mcap"
        clock = [0.0]
        w = BagWriter(path, compression=compression, monotonic=lambda c=clock: c[0])
        for topic, channel in reader.channels.items():
            if topic in TOPICS:
                w.add_topic(topic, channel.type_name, channel.offered_qos,
                            definition=channel.schema_text, type_hash=channel.type_hash)
        t0 = messages[0].log_time_ns
        for m in messages:
            clock[0] = (m.log_time_ns - t0) * 1e-9  # chunks close every 0.5 s of bag time
            w.write(m.topic, m.data, m.log_time_ns)
        summary = w.close()
        out[compression] = (summary.file_bytes, summary.file_bytes / span_min)
    return out


def old_evie_bag(workdir: Path) -> ModuleType:
    """evie_bag as of ``OLD_READER_COMMIT``, imported as ``evie_bag_old`` from ``workdir``."""
    repo = Path(__file__).resolve().parents[1]
    src = "ros2_ws/src/evie_bag/evie_bag"
    package = workdir / "evie_bag_old"
    package.mkdir()

    def git(*args: str) -> str:
        run = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True)
        if run.returncode != 0:
            raise SystemExit(f"bench_bags: cannot check out the old reader ({run.stderr.strip()})"
                             "; section 4 needs a git checkout with that commit")
        return run.stdout

    for name in git("ls-tree", "--name-only", OLD_READER_COMMIT, f"{src}/").split():
        (package / Path(name).name).write_text(git("show", f"{OLD_READER_COMMIT}:{name}"))
    sys.path.insert(0, str(workdir))
    try:
        return importlib.import_module("evie_bag_old")
    finally:
        sys.path.remove(str(workdir))


def bench_read(bags: list[Path], workdir: Path) -> dict[str, dict[str, tuple[float, float]]]:
    """{file: {pass: (old s, new s)}}, best of READ_REPEATS.

    Old and new alternate in ABBA order, so that neither always runs first after the other
    (the machine is shared: its load shifts between passes). ``read_arrays`` runs on the first
    file only: decoding dominates it, and it takes seconds a pass.
    """
    import evie_bag

    old = old_evie_bag(workdir)
    passes = {
        "raw messages": lambda mod, bag: sum(1 for _ in mod.BagReader(bag).messages()),
        "read_arrays": lambda mod, bag: sum(len(a) for a in mod.read_arrays(bag).values()),
    }
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for i, bag in enumerate(bags):
        out[bag.name] = {}
        for name, run in passes.items():
            if name == "read_arrays" and i > 0:
                continue
            best = {"old": math.inf, "new": math.inf}
            counts = set()
            for k in range(READ_REPEATS):
                order = (("old", old), ("new", evie_bag))
                for which, mod in order if k % 2 == 0 else order[::-1]:
                    t0 = time.process_time()  # CPU time: less disturbed by other processes
                    counts.add(run(mod, bag))
                    best[which] = min(best[which], time.process_time() - t0)
            if len(counts) != 1:
                raise SystemExit(f"bench_bags: the readers disagree on {bag.name}: {counts}")
            out[bag.name][f"{name} ({counts.pop():,} msgs)"] = (best["old"], best["new"])
    return out


def read_table(read: dict[str, dict[str, tuple[float, float]]]) -> str:
    """Section 4 as a text table."""
    from evie_bringup.bag_tools.cli_common import format_table

    rows = [(bag, case, f"{old_s:.3f}", f"{new_s:.3f}", f"{old_s / new_s:.2f}")
            for bag, cases in read.items() for case, (old_s, new_s) in cases.items()]
    return format_table(("file", "pass", "old [s]", "new [s]", "old / new"), rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0,
                        help="recording length [s] (default 60)")
    parser.add_argument("--read", nargs="+", type=Path, metavar="BAG",
                        help="only time reading these bags, old parser against new (section 4)")
    args = parser.parse_args()
    from evie_bringup.bag_tools.cli_common import format_bytes, format_table

    if args.read:
        with tempfile.TemporaryDirectory() as tmp:
            read = bench_read(args.read, Path(tmp))
        print(f"== reading: evie_bag on the mcap library against the old hand parser "
              f"(best of {READ_REPEATS})")
        print(read_table(read))
        return 0

    with reserve_domain() as domain, tempfile.TemporaryDirectory() as tmp:
        os.environ["ROS_DOMAIN_ID"] = str(domain)
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        workdir = Path(tmp)
        bag, rec = bench_record(workdir, args.seconds)
        loss = check_loss(bag, rec["published"])
        replay = bench_replay(bag, workdir)
        size = bench_size(bag, workdir)
        read = bench_read([workdir / f"size_{c}.mcap" for c in ("zstd", "lz4", "none")],
                          workdir)

    print(f"== record: 5 topics x 1 kHz for {args.seconds:g} s "
          f"(published in {rec['publish_s']:.2f} s, {rec['late_ticks']} ticks > 5 ms late; "
          f"recorder CPU {rec['recorder_cpu_s']:.1f} s = "
          f"{100 * rec['recorder_cpu_s'] / rec['publish_s']:.0f} % of one core)")
    print(format_table(
        ("topic", "published", "recorded", "lost", "indices 0..N-1"),
        [(t, f"{rec['published']:,}", f"{n:,}", f"{lost:,}", "yes" if exact else "NO")
         for t, (n, lost, exact) in loss.items()]))
    print("\n== replay of that bag (small messages, 50 to 130 bytes)")
    print(format_table(
        ("case", "messages", "msg/s", "received"),
        [(case, f"{n:,}", f"{rate:,.0f}", "-" if got is None else f"{got:,}")
         for case, (n, rate, got) in replay.items()]))
    print("\n== size (same messages, chunks closed every 0.5 s)")
    print(format_table(
        ("compression", "file", "per minute"),
        [(c, format_bytes(b), format_bytes(bpm)) for c, (b, bpm) in size.items()]))
    print(f"\n== reading those files: evie_bag on the mcap library against the old hand "
          f"parser (best of {READ_REPEATS})")
    print(read_table(read))
    total_lost = sum(lost for _, lost, _ in loss.values())
    return 0 if total_lost == 0 and all(exact for *_, exact in loss.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
