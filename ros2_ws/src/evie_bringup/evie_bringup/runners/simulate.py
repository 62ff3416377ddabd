"""`ros2 run evie_bringup simulate SCENARIO.yaml -o DIR`: a scenario run by the ROS-free cores.

The same scenario files as ``stack``, run as fast as the machine allows, written as the same
rosbag2-form MCAP (topics, types, stamps, QoS metadata, docs/conventions.md) into
``DIR/<name>.mcap``. The fast path for making identification data.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

__all__ = ["main", "simulate_to_bag", "TOPICS"]

_EPILOG = """\
What is the same as the lockstep stack: the simulator, observer and controller are the nodes'
own cores with the nodes' own parameters (the scenario's overrides included), stepped in the
lockstep order: sample out, estimate, command, step. On an open-loop scenario
(controller_mode: excitation) /evie/truth is identical to the stack's, sample by sample.

What differs in closed loop, so that the two agree to the sensor-noise level, not exactly:
the stack's director sets a new setpoint when /clock passes its time, through the
controller's parameter service, and the controller may still answer a sample or two with the
old one; simulate applies it to the first sample at or after its time. simulate writes no
/diagnostics (they report the processes' health on the wall clock) and logs every message at
its sample's time.

A scenario simulate cannot run (an unknown key, a bad value, a model or parameter a node
would refuse) gets the same one-line error as stack, and no bag. The bag is written under a
temporary name next to the output and renamed once complete.
"""

#: The recorded topics and their types (the stack's, without /diagnostics).
TOPICS = {
    "/clock": "rosgraph_msgs/msg/Clock",
    "/evie/truth": "evie_msgs/msg/SimTruth",
    "/evie/state": "evie_msgs/msg/VerticalState",
    "/evie/estimate": "evie_msgs/msg/GroundEffectEstimate",
    "/evie/pump_cmd": "evie_msgs/msg/PumpCommand",
}


def simulate_to_bag(scenario, path: Path, *, progress: bool = True):
    """Run ``scenario`` offline into the bag ``path`` (replaced whole, or not at all); its
    robot topics under ``scenario.namespace`` as the stack's (``/NS/evie/truth``, ...).

    Returns
    -------
    evie_bringup.runners.offline.OfflineResult

    Raises
    ------
    BringupError
        The scenario cannot run; nothing is written.
    """
    import shutil
    import tempfile

    from rclpy.serialization import serialize_message

    from evie_bag import BagWriter
    from evie_bringup.bag_tools.ros_types import recorded_loop_qos
    from evie_bringup.runners.offline import run_offline
    from evie_ros_common.topics import under

    # Written under its own name in a temporary folder beside it (the bag's metadata names
    # the file), and moved into place once complete.
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.simulate-"))
    try:
        writer = BagWriter(tmp / path.name, compression=scenario.compression,
                           custom_data={"recorder": "evie_bringup simulate"})
        try:
            names = {t: under(t, scenario.namespace) for t in TOPICS}
            for topic, type_name in TOPICS.items():
                if topic != "/evie/estimate" or scenario.controller_mode != "excitation":
                    writer.add_topic(names[topic], type_name, recorded_loop_qos())

            def emit(topic: str, msg, log_ns: int) -> None:
                writer.write(names[topic], serialize_message(msg), log_ns)

            result = run_offline(scenario, emit, progress=progress)
            writer.close()
        finally:
            if not writer.closed:
                writer.abort()
        os.replace(tmp / path.name, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return result


def main(argv: list[str] | None = None) -> int:
    """Command line; exit 0, or 1 with one line on stderr."""
    from evie_bag import BagError
    from evie_bringup.errors import BringupError
    from evie_bringup.runners.scenario import load_scenario

    parser = argparse.ArgumentParser(prog="simulate", description=__doc__.splitlines()[0],
                                     epilog=_EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenario", help="scenario YAML (the stack's)")
    parser.add_argument("-o", "--output-dir", default="out", help="where the bag goes")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    parser.add_argument("--namespace", help="the robot's namespace (/NS/evie/... in the bag, "
                        "as stack --namespace; overrides the scenario's)")
    args = parser.parse_args(argv)
    try:
        scenario = load_scenario(Path(args.scenario))
        if args.namespace is not None:
            scenario = dataclasses.replace(scenario, namespace=args.namespace)
        out = Path(args.output_dir)
        out.mkdir(parents=True, exist_ok=True)
        bag = out / f"{scenario.name}.mcap"
        result = simulate_to_bag(scenario, bag, progress=not args.quiet)
    except (BringupError, BagError, OSError) as exc:
        print(f"simulate: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("simulate: stopped on request; no bag written", file=sys.stderr)
        return 1
    print(f"simulate: {scenario.name}: {result.sim_time:.2f} s simulated in "
          f"{result.wall_time:.2f} s ({result.real_time_factor:.1f}x real time)")
    print(f"simulate: bag {bag}")
    if result.observer is not None:  # what the observer's measurement gate did (/diagnostics)
        from evie_estimator.observers.measurement_gate import GATE_COUNTS

        counts = result.observer.counts
        print("simulate: observer gate: " + ", ".join(f"{k} {counts[k]}" for k in GATE_COUNTS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
