"""``ros2 run evie_bringup import LOG.csv -o BAG.mcap``: a rig log as a bag of this project.

The log (columns, units and what each row holds: :mod:`evie_bringup.bag_tools.rig_log`) becomes the
topics the simulator and the controller publish, on the project's time base
(docs/conventions.md), so that ``identify``, ``replay`` and ``report`` take it unchanged:

- ``/evie/truth`` (``SimTruth``) at every sample: height, velocity, ground and drag force and
  external force from the log (a rig has no other truth than its measurements); the
  ``pump_voltage`` applied over the step that led to the sample (the row before's command)
  and ``jet_force = k_T V^2``; ``contact_force`` and ``net_weight`` NaN (not measured);
- ``/evie/state`` (``VerticalState``) at every sample: the same height and velocity, noise
  variances 0 (unknown);
- ``/evie/pump_cmd`` (``PumpCommand``) at every sample with a voltage: the row's voltage,
  stamped t_k, ``height_setpoint`` NaN (open loop);
- ``/clock`` at every sample, as the simulator publishes it when it drives sim time.

Stamps and log times are the log's times (log times as a recorder on sim time writes them),
frame ``surface``. Schemas, type hashes and the channels' QoS metadata are what ``record``
writes for the nodes' publishers; the rosbag2 metadata's ``custom_data`` says what came from
the log, what was derived (and with which filter) and what was assumed. The bag is written
next to the output and renamed into place when complete: a failure leaves no file.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from evie_bag import BagError, BagExistsError, BagWriter, WriteSummary
from evie_bringup.bag_tools.cli_common import OneLineParser
from evie_bringup.bag_tools.rig_log import (
    VELOCITY_FILTERS,
    BagSamples,
    bag_samples,
    read_rig_log,
    velocity_filter_name,
)
from evie_bringup.bag_tools.ros_types import recorded_loop_qos
from evie_bringup.errors import BringupError, RigLogError
from evie_estimator.identification.records import DEFAULT_K_THRUST

__all__ = ["FRAME_ID", "TOPICS", "import_rig_log", "main"]

#: Topics written, in the order of one sample's messages (the simulator publishes /clock and
#: the truth, then the state; the command answers the sample).
TOPICS = {
    "/clock": "rosgraph_msgs/msg/Clock",
    "/evie/truth": "evie_msgs/msg/SimTruth",
    "/evie/state": "evie_msgs/msg/VerticalState",
    "/evie/pump_cmd": "evie_msgs/msg/PumpCommand",
}
#: Header frame of every message (the simulator's default ``frame_id``).
FRAME_ID = "surface"
DEFAULT_WINDOW = 9


def _write(samples: BagSamples, path: Path, k_thrust: float) -> WriteSummary:
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    from evie_msgs.msg import PumpCommand, SimTruth, VerticalState
    from evie_ros_common.stamps import set_stamp

    offered = recorded_loop_qos()
    custom = {"recorder": "evie_bringup import", "k_thrust": f"{k_thrust:g}",
              **{f"import.{k}": v for k, v in samples.notes.items()}}
    # Lists of Python floats: attribute stores take them much faster than numpy scalars.
    cols = {name: getattr(samples, name).tolist() for name in (
        "height", "velocity", "ground_force", "drag_force", "external_force", "pump_voltage",
        "jet_force", "command")}
    nan = math.nan
    bag = BagWriter(path, custom_data=custom)
    with bag:
        for topic, type_name in TOPICS.items():
            if topic != "/evie/pump_cmd" or any(v == v for v in cols["command"]):
                bag.add_topic(topic, type_name, offered)
        for k, t_ns in enumerate(samples.stamp_ns.tolist()):
            clock = Clock()
            set_stamp(clock.clock, t_ns)
            truth = SimTruth(height=cols["height"][k], velocity=cols["velocity"][k],
                             ground_force=cols["ground_force"][k],
                             drag_force=cols["drag_force"][k], jet_force=cols["jet_force"][k],
                             external_force=cols["external_force"][k], contact_force=nan,
                             net_weight=nan, pump_voltage=cols["pump_voltage"][k])
            state = VerticalState(height=cols["height"][k], velocity=cols["velocity"][k],
                                  height_variance=0.0, velocity_variance=0.0)
            messages = [("/clock", clock), ("/evie/truth", truth), ("/evie/state", state)]
            volts = cols["command"][k]
            if volts == volts:  # NaN: the log has no voltage for this sample
                messages.append(("/evie/pump_cmd", PumpCommand(voltage=volts,
                                                               height_setpoint=nan)))
            for topic, msg in messages:
                if topic != "/clock":
                    msg.header.stamp = clock.clock
                    msg.header.frame_id = FRAME_ID
                bag.write(topic, serialize_message(msg), t_ns)
    return bag.close()


def import_rig_log(
    log_path: str | os.PathLike[str],
    output: str | os.PathLike[str],
    *,
    k_thrust: float,
    velocity_filter: str = "savgol",
    window: int = DEFAULT_WINDOW,
    allow_missing: bool = False,
    overwrite: bool = False,
) -> tuple[WriteSummary, BagSamples, list[str]]:
    """Read, check and write a rig log as a bag; the summary, the samples, ignored columns.

    The whole log is checked before anything is written; the bag is written into a
    temporary directory next to ``output`` (so that the rosbag2 metadata names the final
    file) and renamed into place when closed.

    Raises
    ------
    RigLogError
        The log is not a valid rig log (one line naming file, line and column) or a filter
        setting does not fit it.
    evie_bag.BagError
        ``output`` exists (without ``overwrite``) or cannot be created.
    """
    output = Path(output)
    if not (k_thrust > 0 and k_thrust < float("inf")):
        raise RigLogError(f"--k-thrust {k_thrust} N/V^2 is not a positive number")
    if output.suffix != ".mcap":
        raise RigLogError(f"output {output} must end in .mcap")
    if output.exists() and not overwrite:
        raise BagExistsError(f"{output} exists; refusing to overwrite it (use --overwrite)")
    if not output.parent.is_dir():
        raise BagError(f"cannot create {output}: {output.parent} is not a directory")
    log = read_rig_log(log_path, allow_missing=allow_missing)
    samples = bag_samples(log, k_thrust=k_thrust, velocity_filter=velocity_filter,
                          window=window)
    tmp = Path(tempfile.mkdtemp(dir=output.parent, prefix=f".{output.name}.import-"))
    try:
        summary = _write(samples, tmp / output.name, k_thrust)
        if overwrite:
            os.replace(tmp / output.name, output)
        else:
            os.link(tmp / output.name, output)  # fails if the output appeared meanwhile
    except FileExistsError:
        raise BagExistsError(
            f"{output} exists; refusing to overwrite it (use --overwrite)"
        ) from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dataclasses.replace(summary, path=str(output)), samples, log.ignored


def _parser() -> OneLineParser:
    p = OneLineParser(
        prog="import",
        description="Write a rig log (CSV, one row per sample) as a bag with this project's "
                    "topics and conventions (/evie/truth, /evie/state, /evie/pump_cmd, "
                    "/clock), which identify, replay and report take unchanged.",
        epilog="Columns (header row, unit in brackets, SI without one): time [s|ms]; "
               "height [m|mm]; velocity [m/s|mm/s] (derived from height when absent); "
               "pump_voltage [V], the command applied from that sample on (it becomes the "
               "/evie/pump_cmd stamped at the row and the truth's voltage of the next sample); "
               "ground_force [N] (load cell); drag_force [N]; external_force [N], the mean "
               "over the interval that ends at the row (0 when absent). pump_voltage, "
               "ground_force and drag_force are required (identify needs them) unless "
               "--allow-missing. Lines starting with # are comments; other columns are "
               "ignored. Bad input gets one line naming file, line and column, exit code 2, "
               "and no output file.",
    )
    p.add_argument("log", help="rig log (.csv)")
    p.add_argument("-o", "--output", required=True, metavar="BAG.mcap", help="bag to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing bag")
    p.add_argument("--velocity-filter", choices=VELOCITY_FILTERS, default="savgol",
                   help="how velocity is derived from height when the log has none: savgol = "
                        + velocity_filter_name("savgol", DEFAULT_WINDOW).replace(
                            f"window {DEFAULT_WINDOW}", "window --window")
                        + " (default; needs evenly spaced samples); central = "
                        + velocity_filter_name("central", 0))
    p.add_argument("--window", type=int, default=DEFAULT_WINDOW, metavar="N",
                   help=f"Savitzky-Golay window [samples], odd (default {DEFAULT_WINDOW})")
    p.add_argument("--k-thrust", type=float, default=DEFAULT_K_THRUST, metavar="K",
                   help="pump thrust coefficient k_T [N/V^2] for the truth's jet_force = "
                        f"k_T V^2 (default {DEFAULT_K_THRUST:g}, identify's)")
    p.add_argument("--allow-missing", action="store_true",
                   help="import a log without pump_voltage, ground_force or drag_force: "
                        "they become NaN (no /evie/pump_cmd without pump_voltage); such a bag "
                        "replays and reports, but identify needs all three")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``ros2 run evie_bringup import``; returns the exit code."""
    from evie_bringup.bag_tools.record import summary_text  # imports rclpy: only when run

    args = _parser().parse_args(argv)
    try:
        summary, samples, ignored = import_rig_log(
            args.log, args.output,
            k_thrust=args.k_thrust,
            velocity_filter=args.velocity_filter, window=args.window,
            allow_missing=args.allow_missing, overwrite=args.overwrite)
    except (BringupError, BagError, OSError) as err:
        print(f"import: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("import: interrupted; nothing written", file=sys.stderr)
        return 130
    print(summary_text(summary))
    print(f"import: velocity {samples.notes['velocity']}")
    if ignored:
        print(f"import: ignored columns: {', '.join(ignored)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
