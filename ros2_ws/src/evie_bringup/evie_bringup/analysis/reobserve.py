"""A recorded run seen by another observer: a bag's samples fed to the observer core again.

The observer node is a thin wrapper of its ROS-free core (``evie_estimator.observers.config``,
``ObserverRuntime``), which estimates on the messages' stamps alone; so the bag's
/evie/state, /evie/pump_cmd and (with ``external_force_topic: /evie/truth``) /evie/truth,
fed to a fresh core with other parameters (another lifted form, another model), give what
an observer node with those parameters would have published during the run. ``make demo``
compares the paper's form with the shipped one this way.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from evie_ros_common.topics import resolve

__all__ = ["Estimates", "reobserve"]

_FIELDS = ("height", "velocity", "ground_force", "drag_force")


@dataclass(frozen=True)
class Estimates:
    """Estimates by sample stamp (shape (N,) each), as a bag's topic arrays hold them."""

    stamp_ns: np.ndarray
    fields: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.stamp_ns.size)

    def __contains__(self, name: str) -> bool:
        return name in self.fields

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]

    def time(self, origin_ns: int = 0) -> np.ndarray:
        """Sample times [s] from ``origin_ns``."""
        return (self.stamp_ns - origin_ns) * 1e-9


def reobserve(arrays: Any, parameters: Mapping[str, Any]) -> Estimates:
    """Run the observer core with the node ``parameters`` over a bag's samples.

    Parameters
    ----------
    arrays : evie_bag.BagArrays
        The bag read with ``read_arrays`` (/evie/state, /evie/pump_cmd, and /evie/truth when
        the parameters name it as the external force).
    parameters : mapping
        Observer node parameters (``model_file`` among them), as for the node.

    Raises
    ------
    ValueError
        (named subclasses) parameters or a model the node would refuse.
    """
    from evie_estimator.observers.config import build_observer, resolve_values
    from evie_model.model_file import load_model, resolve_model_path

    v = resolve_values({k: p for k, p in parameters.items() if k != "use_sim_time"})
    model = load_model(resolve_model_path(v["model_file"]))
    # stamps only, no clock: no input is late, no sample is predicted for want of one
    rt = build_observer(v, model).runtime()
    state, pump = arrays["/evie/state"], arrays["/evie/pump_cmd"]
    events = [(s, 1, ("state", k)) for k, s in enumerate(state.stamp_ns.tolist())]
    events += [(s, 0, ("pump", k)) for k, s in enumerate(pump.stamp_ns.tolist())]
    if v["external_force_topic"]:
        truth = arrays[resolve(v["external_force_topic"])]  # evie/truth: the robot's
        events += [(s, 0, ("force", k)) for k, s in enumerate(truth.stamp_ns.tolist())]
    events.sort(key=lambda e: (e[0], e[1]))  # a sample's inputs before the sample
    out: dict[int, Any] = {}
    for stamp, _, (kind, k) in events:
        if kind == "state":
            rt.add_measurement(stamp, float(state["height"][k]), float(state["velocity"][k]),
                               stamp, 0)
        elif kind == "pump":
            rt.add_pump_voltage(stamp, float(pump["voltage"][k]), stamp)
        else:
            rt.add_external_force(stamp, float(truth["external_force"][k]), stamp)
        for est in rt.poll(stamp, 0):
            out[est.stamp_ns] = est
    stamps = np.array(sorted(out), dtype=np.int64)
    X = np.array([out[s].X for s in stamps]).reshape(-1, 4)
    std = np.array([out[s].std for s in stamps]).reshape(-1, 4)
    fields = {name: X[:, i] for i, name in enumerate(_FIELDS)}
    fields.update({f"{name}_std": std[:, i] for i, name in enumerate(_FIELDS)})
    fields["status"] = np.array([int(out[s].status) for s in stamps], dtype=np.int64)
    fields["model_check"] = np.array([out[s].check for s in stamps])
    return Estimates(stamps, fields)
