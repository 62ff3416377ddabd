"""Controller core cost: design time (dlqr) and per-estimate law update, LQR vs PID vs constant.

    python benchmarks/bench_controller.py
"""

from __future__ import annotations

import sys
import time

import numpy as np
from evaluation import identify_from_plant

from evie_controller.actuator import ActuatorLimits
from evie_controller.constant import ConstantLaw
from evie_controller.lqr import LqrLaw, LqrWeights, design_lqr
from evie_controller.metadata import usable_setpoints
from evie_controller.pid import PidGains, PidLaw
from evie_controller.plant import LiftedPlant
from evie_model.plant_params import PlantParams


def best_of(fn, repeat: int = 5, number: int = 1) -> float:
    """Best wall time of `number` calls [s per call]."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def main() -> int:
    model = identify_from_plant(PlantParams(net_weight=0.315), duration=60.0, seed=1)
    plant = LiftedPlant.from_lifted(model)
    limits = ActuatorLimits()
    sp = usable_setpoints(model.source, 0.5e-3, 20e-3, 1.0)[0]
    t_design = best_of(lambda: design_lqr(plant, LqrWeights()), number=20)
    print(f"design_lqr (dlqr on the 6-state augmented plant): {t_design * 1e3:.3f} ms")
    rng = np.random.default_rng(0)
    X0 = plant.equilibrium(3e-3).X
    Xs = X0 + rng.standard_normal((1000, 4)) * np.array([5e-5, 2e-3, 5e-3, 5e-3])
    laws = {
        "lqr": LqrLaw(design_lqr(plant), limits, sp, 3e-3),
        "pid": PidLaw(plant, PidGains(), limits, sp, 3e-3),
        "constant": ConstantLaw(plant, limits, sp, 3e-3),
    }
    for name, law in laws.items():
        it = iter(np.tile(Xs, (50, 1)))
        t = best_of(lambda law=law, it=it: law.update(next(it)), repeat=5, number=5000)
        print(f"{name:8s} update: {t * 1e6:6.2f} us per estimate "
              f"({1.0 / t / 1e3:.0f} kHz max)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
