"""evie_bag's reader against the maintained libraries that read the same bags: why it is kept.

evie_bag parses MCAP records with the ``mcap`` library but frames the messages inside chunks
and walks the file itself (``evie_bag.reader``'s docstring). The peers, timed in the same run
on the same bag (CPU time, best of ``--repeats``, interleaved):

- raw pass, every message's bytes: ``evie_bag.BagReader.messages`` against
  ``mcap.reader.make_reader(...).iter_messages`` and ``rosbags.highlevel.AnyReader.messages``;
- decoded to per-field arrays: ``evie_bag.read_arrays`` against ``mcap_ros2``'s
  ``read_ros2_messages`` and rosbags' ``deserialize``, each collecting the same fields into
  lists (what identify and report need);
- a bag cut at ``--cut`` of its length (a killed recorder: closed chunks, no summary): how
  many messages each one still gives, or the error it stops with.

The bag is the excitation scenario (360 s at 100 Hz) through ``simulate``'s cores (the same
bytes the stack's recorder writes).

Run: python benchmarks/bench_bag_libraries.py [--repeats 3] [--cut 0.6]
"""

from __future__ import annotations

import argparse
import math
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from ament_index_python.packages import get_package_share_directory


def make_bag(workdir: Path) -> Path:
    from evie_bringup.runners.scenario import load_scenario
    from evie_bringup.runners.simulate import simulate_to_bag

    share = Path(get_package_share_directory("evie_bringup")) / "scenarios"
    scenario = load_scenario(share / "excitation.yaml")
    path = workdir / "excitation.mcap"
    simulate_to_bag(scenario, path, progress=False)
    return path


def _fields(msg: object, names: dict[str, list[str]], topic: str) -> list[str]:
    if topic not in names:
        names[topic] = [n for n in ("height", "velocity", "ground_force", "drag_force",
                                    "external_force", "voltage") if hasattr(msg, n)]
    return names[topic]


def evie_raw(path: Path) -> int:
    from evie_bag import BagReader

    with BagReader(path) as reader:
        return sum(1 for _ in reader.messages())


def mcap_raw(path: Path) -> int:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def rosbags_raw(path: Path) -> int:
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        return sum(1 for _ in reader.messages())


def evie_arrays(path: Path) -> int:
    from evie_bag import read_arrays

    return sum(len(a) for a in read_arrays(path).values())


def mcap_ros2_arrays(path: Path) -> int:
    from mcap_ros2.reader import read_ros2_messages

    cols: dict[str, dict[str, list[float]]] = {}
    names: dict[str, list[str]] = {}
    n = 0
    for m in read_ros2_messages(str(path)):
        topic, msg = m.channel.topic, m.ros_msg
        col = cols.setdefault(topic, {})
        for f in _fields(msg, names, topic):
            col.setdefault(f, []).append(getattr(msg, f))
        n += 1
    return n


def rosbags_arrays(path: Path) -> int:
    from rosbags.highlevel import AnyReader

    cols: dict[str, dict[str, list[float]]] = {}
    names: dict[str, list[str]] = {}
    n = 0
    with AnyReader([path]) as reader:
        for conn, _, data in reader.messages():
            msg = reader.deserialize(data, conn.msgtype)
            col = cols.setdefault(conn.topic, {})
            for f in _fields(msg, names, conn.topic):
                col.setdefault(f, []).append(getattr(msg, f))
            n += 1
    return n


PEERS: dict[str, dict[str, Callable[[Path], int]]] = {
    "raw pass": {"evie_bag": evie_raw, "mcap": mcap_raw, "rosbags": rosbags_raw},
    "decoded to arrays": {"evie_bag": evie_arrays, "mcap_ros2": mcap_ros2_arrays,
                          "rosbags": rosbags_arrays},
}


def timed(fn: Callable[[Path], int], path: Path) -> tuple[float, int]:
    t0 = time.process_time()
    n = fn(path)
    return time.process_time() - t0, n


def cut_copy(path: Path, fraction: float) -> Path:
    data = path.read_bytes()
    out = path.with_name("cut.mcap")
    out.write_bytes(data[:int(len(data) * fraction)])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cut", type=float, default=0.6, help="fraction of the file kept")
    args = ap.parse_args(argv)
    workdir = Path(tempfile.mkdtemp(prefix="bench_bag_libraries_"))
    try:
        bag = make_bag(workdir)
        print(f"bag: the excitation scenario (360 s at 100 Hz), "
              f"{bag.stat().st_size / 1e6:.1f} MB\n")
        print("| pass | reader | messages | CPU [s], best of "
              f"{args.repeats} | x evie_bag's |")
        print("|---|---|---|---|---|")
        for name, peers in PEERS.items():
            best = dict.fromkeys(peers, math.inf)
            counts: dict[str, int] = {}
            for k in range(args.repeats):
                order = list(peers.items())
                for who, fn in order if k % 2 == 0 else order[::-1]:
                    t, counts[who] = timed(fn, bag)
                    best[who] = min(best[who], t)
            for who in peers:
                print(f"| {name} | {who} | {counts[who]:,} | {best[who]:.3f} | "
                      f"{best[who] / best['evie_bag']:.1f} |")
        cut = cut_copy(bag, args.cut)
        print(f"\nthe bag cut at {args.cut:.0%} of its bytes (no summary, no footer):")
        for who, fn in (("evie_bag", evie_raw), ("mcap", mcap_raw), ("rosbags", rosbags_raw)):
            try:
                print(f"  {who}: {fn(cut):,} messages")
            except Exception as err:  # noqa: BLE001  what each library stops with, shown
                print(f"  {who}: {type(err).__name__}: {str(err)[:100]}")
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
