"""Make the example rig log that evie_bringup ships (examples/rig_log_example.csv).

The first 30 s of the shipped excitation scenario (scenarios/excitation.yaml: lockstep at
100 Hz, random pump voltage steps with dither, pushes toward and away from the surface),
written as a laboratory rig logs such a run: height as the simulated sensor measured it
(0.05 mm noise), in mm to 0.1 um; no velocity (``import`` derives it from height); the pump
voltage commanded at each sample; the simulator's ground force, drag and pushes, to 0.1 mN.
The voltage and force columns follow the rig log's time base (evie_bringup.bag_tools.rig_log), as
``export --rig-log`` writes them.

Run: python scripts/make_rig_log_example.py  (after scripts/setup.sh; source scripts/env.sh)
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUTPUT = ROOT / "ros2_ws/src/evie_bringup/examples/rig_log_example.csv"
#: The run: the start of the shipped excitation scenario (identification's), this long [s].
DURATION = 30.0
HEADER = """\
# Example rig log for `ros2 run evie_bringup import` (docs/identify.md).
# Made by scripts/make_rig_log_example.py from the first 30 s of the simulated excitation
# run (scenarios/excitation.yaml, 100 Hz):
# height as the simulated sensor measured it (0.05 mm noise), no velocity column (import
# derives it), pump voltage commanded from each sample on, the simulator's forces; external
# force is the mean push over the interval that ends at the sample.
"""


def main() -> int:
    from ament_index_python.packages import get_package_share_directory

    from evie_bag import read_arrays
    from evie_bringup.bag_tools.rig_log import rig_log_columns, write_rig_log
    from evie_bringup.runners.scenario import load_scenario
    from evie_bringup.runners.stack import run

    full = load_scenario(Path(get_package_share_directory("evie_bringup")) / "scenarios" /
                         "excitation.yaml")
    scenario = dataclasses.replace(
        full, name="rig_example", duration=DURATION,
        pushes=tuple(p for p in full.pushes if p.time + p.duration < DURATION))
    with tempfile.TemporaryDirectory() as tmp:
        bag = run(scenario, Path(tmp), progress=False).bag
        arrays = read_arrays(bag, ["/evie/truth", "/evie/state", "/evie/pump_cmd"])
    truth, state, pump = (arrays[t] for t in ("/evie/truth", "/evie/state", "/evie/pump_cmd"))
    cols = rig_log_columns(truth.fields, truth.stamp_ns, pump["voltage"], pump.stamp_ns)
    if not np.array_equal(state.stamp_ns, truth.stamp_ns):
        raise SystemExit("make_rig_log_example: state and truth samples differ")
    OUTPUT.parent.mkdir(parents=True, exist_ok=True)
    write_rig_log(OUTPUT, cols, state["height"], header=HEADER)
    print(f"wrote {OUTPUT} ({len(cols['time'])} samples, {OUTPUT.stat().st_size:,} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
