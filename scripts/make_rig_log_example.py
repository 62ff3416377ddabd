"""Make the example rig log that evie_bringup ships (examples/rig_log_example.csv).

A 30 s excitation run of the simulator (lockstep at 100 Hz: random pump voltage steps with
dither, three pushes toward the surface and three away), written as a laboratory rig logs
such a run: height as the simulated sensor measured it (0.05 mm noise), in mm to 0.1 um; no
velocity (``import`` derives it from height); the pump voltage commanded at each sample; the
simulator's ground force, drag and pushes, to 0.1 mN. The voltage and force columns follow
the rig log's time base (evie_bringup.rig_log): ``export --rig-log`` gives them.

Run: python scripts/make_rig_log_example.py  (after scripts/setup.sh; source scripts/env.sh)
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUTPUT = ROOT / "ros2_ws/src/evie_bringup/examples/rig_log_example.csv"
SCENARIO = """
name: rig_example
duration: 30.0
mode: lockstep
rate_hz: 100.0
process: single
seed: 3
controller_mode: excitation
excitation: {voltage: [9.0, 15.0], hold: [0.4, 2.5], dither: 0.15, seed: 11}
sim: {net_weight: 0.315, initial_height: 0.0027}
pushes:
  - {time: 3.00, force: -2.81, duration: 0.078}
  - {time: 7.85, force: 2.16, duration: 0.02}
  - {time: 12.02, force: -1.74, duration: 0.076}
  - {time: 16.28, force: 2.98, duration: 0.016}
  - {time: 21.10, force: -3.62, duration: 0.081}
  - {time: 25.52, force: 1.52, duration: 0.024}
"""
HEADER = """\
# Example rig log for `ros2 run evie_bringup import` (README: "Identifying from your own rig").
# Made by scripts/make_rig_log_example.py from a 30 s simulated excitation run at 100 Hz:
# height as the simulated sensor measured it (0.05 mm noise), no velocity column (import
# derives it), pump voltage commanded from each sample on, the simulator's forces; external
# force is the mean push over the interval that ends at the sample.
"""


def main() -> int:
    from evie_bag import read_arrays
    from evie_bringup.rig_log import rig_log_columns
    from evie_bringup.scenario import load_scenario
    from evie_bringup.stack import run

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rig_example.yaml"
        path.write_text(SCENARIO)
        bag = run(load_scenario(path), Path(tmp), progress=False).bag
        arrays = read_arrays(bag, ["/evie/truth", "/evie/state", "/evie/pump_cmd"])
    truth, state, pump = (arrays[t] for t in ("/evie/truth", "/evie/state", "/evie/pump_cmd"))
    cols = rig_log_columns(truth.fields, truth.stamp_ns, pump["voltage"], pump.stamp_ns)
    if not np.array_equal(state.stamp_ns, truth.stamp_ns):
        raise SystemExit("make_rig_log_example: state and truth samples differ")
    measured_mm = state["height"] * 1e3
    OUTPUT.parent.mkdir(parents=True, exist_ok=True)
    with open(OUTPUT, "w") as f:
        f.write(HEADER)
        f.write("time [s],height [mm],pump_voltage [V],ground_force [N],drag_force [N],"
                "external_force [N]\n")
        for k in range(len(cols["time"])):
            f.write(f"{cols['time'][k]:.2f},{measured_mm[k]:.4f},{cols['pump_voltage'][k]:.3f},"
                    f"{cols['ground_force'][k]:.4f},{cols['drag_force'][k]:.4f},"
                    f"{cols['external_force'][k]:.4f}\n")
    print(f"wrote {OUTPUT} ({len(cols['time'])} samples, {OUTPUT.stat().st_size:,} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
