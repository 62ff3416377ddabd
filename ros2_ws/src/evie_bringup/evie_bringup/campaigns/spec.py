"""Campaign files: a base scenario, what varies over it, and each run's scenario. ROS-free.

A campaign file (YAML) names a base scenario (the stack's format) and what varies::

    name: envelope
    scenario: ../scenarios/closed_loop.yaml   # relative to the campaign file
    seed: 7                                   # every draw and every run's sensor seed
    runs: 50                                  # draws per grid point (default 1)
    set:                                      # the same for every run
      duration: 20.0
    grid:                                     # every combination of these values
      sim.net_weight: [0.29, 0.31, 0.33]
    draws:                                    # drawn per run, seeded
      pushes[0].force: {uniform: [-5.0, 5.0]}
      sim.sensor_height_noise: {choice: [5.0e-5, 1.0e-4]}

A key is a scenario key (``duration``, ``model_file``, ``controller_mode``), a node parameter
(``sim.``, ``observer.``, ``controller.`` and its name, as in a scenario's node sections) or a
field of an event of the base scenario (``pushes[0].force``,
``buoyancy_changes[0].delta``, ``setpoints[1].height``, ``plant_changes[0].k_thrust``;
``time`` too). Distributions: ``uniform: [lo, hi]``,
``loguniform: [lo, hi]`` (both > 0) and ``choice: [a, b, ...]``.

Run ``i`` takes grid point ``i // runs`` and draw ``d = i % runs``: its values from a
generator seeded by ``(seed, d)`` and its scenario seed (the sensor's noise) from the same
sequence. Every grid point thus meets the same draws (paired comparisons: LQR and PID face the
same pushes and the same noise), and a run's result depends on its index and the campaign
alone, never on how runs are batched or where they run.
Everything is checked when the file loads, before anything runs or is written: unknown keys,
a value or a distribution's bounds that the node's parameter table (the one validator) or the
scenario refuses, each in one line naming the key.
"""

from __future__ import annotations

import copy
import itertools
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evie_bringup.errors import BringupError

__all__ = ["CampaignError", "CampaignSpec", "Distribution", "MAX_RUNS", "load_campaign",
           "run_seed"]

#: Most runs a campaign may have (a file cannot ask for a billion).
MAX_RUNS = 1_000_000
#: Largest campaign file [bytes].
MAX_CAMPAIGN_BYTES = 256 * 1024
_KINDS = ("uniform", "loguniform", "choice")
_TOP_KEYS = {"name", "scenario", "seed", "runs", "set", "grid", "draws"}
_EVENT_KEY = re.compile(r"^(setpoints|pushes|buoyancy_changes|voltage_steps|plant_changes)"
                        r"\[(\d+)\]\.(\w+)$")
_NODES = ("sim", "observer", "controller")
_SCENARIO_KEYS = ("duration", "model_file", "controller_mode", "rate_hz")


class CampaignError(BringupError):
    """A campaign file that cannot run: the message is one line naming the key."""


@dataclass(frozen=True)
class Distribution:
    """One drawn key: ``kind`` (uniform, loguniform, choice) over ``values``."""

    kind: str
    values: tuple[Any, ...]

    def draw(self, rng: np.random.Generator) -> Any:
        """One value, from ``rng``."""
        if self.kind == "choice":
            return self.values[int(rng.integers(len(self.values)))]
        lo, hi = self.values
        if self.kind == "uniform":
            return float(rng.uniform(lo, hi))
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))

    @property
    def extremes(self) -> tuple[Any, ...]:
        """The values that bound every draw (both ends, or every choice)."""
        return self.values


@dataclass(frozen=True)
class CampaignSpec:
    """A loaded, checked campaign.

    Attributes
    ----------
    name : str
        The campaign's name.
    path : Path
        Its file (relative scenario and model paths resolve from its folder).
    base : dict
        The base scenario's mapping, with ``set`` applied.
    base_path : Path
        The base scenario's file.
    seed : int
        The campaign seed.
    runs_per_point : int
        Draws per grid point.
    grid : dict
        Key -> the values of that grid axis.
    draws : dict
        Key -> its Distribution.
    """

    name: str
    path: Path
    base: dict[str, Any]
    base_path: Path
    seed: int
    runs_per_point: int
    grid: dict[str, tuple[Any, ...]] = field(default_factory=dict)
    draws: dict[str, Distribution] = field(default_factory=dict)

    @property
    def points(self) -> list[dict[str, Any]]:
        """The grid points, in order (one empty point without a grid)."""
        keys = list(self.grid)
        return [dict(zip(keys, combo, strict=True))
                for combo in itertools.product(*(self.grid[k] for k in keys))]

    @property
    def n_runs(self) -> int:
        """Runs in the campaign."""
        return math.prod(len(v) for v in self.grid.values()) * self.runs_per_point

    @property
    def varied(self) -> list[str]:
        """Every key that varies (grid first, then draws)."""
        return [*self.grid, *self.draws]

    def run_values(self, index: int) -> dict[str, Any]:
        """The varied keys' values of run ``index``."""
        point = self.points[index // self.runs_per_point]
        draw = index % self.runs_per_point
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, draw, 1]))
        return {**point, **{k: d.draw(rng) for k, d in self.draws.items()}}

    def seed_of(self, index: int) -> int:
        """The scenario seed of run ``index`` (that of its draw: paired across the grid)."""
        return run_seed(self.seed, index % self.runs_per_point)

    def run_mapping(self, index: int) -> dict[str, Any]:
        """The full scenario mapping of run ``index`` (its values and its seed applied)."""
        mapping = apply(self.base, self.run_values(index))
        mapping["seed"] = self.seed_of(index)
        mapping["name"] = f"{self.name}_run{index:06d}"
        return mapping


def run_seed(seed: int, index: int) -> int:
    """The scenario seed of run ``index`` (the simulator's sensor noise)."""
    return int(np.random.SeedSequence([seed, index, 0]).generate_state(1)[0] % (2**31 - 1))


def apply(base: Mapping[str, Any], values: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with every ``key: value`` of ``values`` set (keys as in the module doc)."""
    out = copy.deepcopy(dict(base))
    for key, value in values.items():
        event = _EVENT_KEY.match(key)
        if event:
            kind, i, name = event.group(1), int(event.group(2)), event.group(3)
            out[kind][i][name] = value
        elif "." in key:
            node, name = key.split(".", 1)
            out.setdefault(node, {})
            out[node][name] = value
        else:
            out[key] = value
    return out


def _check_key(key: str, base: Mapping[str, Any], fixed: bool = False) -> None:
    """Refuse a key a campaign cannot set (``fixed``: in ``set``, where any scenario key but
    a whole node section may be given)."""
    event = _EVENT_KEY.match(key)
    if event:
        kind, i = event.group(1), int(event.group(2))
        events = base.get(kind) or []
        if i >= len(events):
            raise CampaignError(f"{key}: the base scenario has {len(events)} {kind}")
        if event.group(3) not in events[i]:
            raise CampaignError(f"{key}: {kind} have the fields {', '.join(events[i])}")
        return
    if "." in key:
        from evie_bringup.runners.scenario import node_table

        node, name = key.split(".", 1)
        if node not in _NODES:
            raise CampaignError(f"{key}: not a node (sim, observer, controller)")
        if name not in node_table(node):
            raise CampaignError(f"{key}: not a parameter of the {node} node")
        return
    from evie_bringup.runners.scenario import SCENARIO_KEYS

    if fixed and key in SCENARIO_KEYS and key not in _NODES:
        return
    if key not in _SCENARIO_KEYS:
        raise CampaignError(f"{key}: not a key a campaign can vary (scenario keys: "
                            f"{', '.join(_SCENARIO_KEYS)}; node parameters as sim.NAME; event "
                            f"fields as pushes[0].force)")


def _distribution(key: str, raw: Any) -> Distribution:
    if not isinstance(raw, dict) or len(raw) != 1 or next(iter(raw)) not in _KINDS:
        raise CampaignError(f"draws.{key}: must be one of {{uniform: [lo, hi]}}, "
                            f"{{loguniform: [lo, hi]}}, {{choice: [...]}}")
    kind, values = next(iter(raw.items()))
    if not isinstance(values, list) or not values or len(values) > 10_000:
        raise CampaignError(f"draws.{key}.{kind}: must be a non-empty list")
    if kind == "choice":
        return Distribution(kind, tuple(values))
    if len(values) != 2 or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                   and math.isfinite(v) for v in values):
        raise CampaignError(f"draws.{key}.{kind}: must be [lo, hi], two finite numbers")
    lo, hi = float(values[0]), float(values[1])
    if not lo <= hi or (kind == "loguniform" and lo <= 0.0):
        raise CampaignError(f"draws.{key}.{kind}: needs lo <= hi" +
                            (" and lo > 0" if kind == "loguniform" else "") +
                            f", got [{lo:g}, {hi:g}]")
    return Distribution(kind, (lo, hi))


def _check_values(spec: CampaignSpec) -> None:
    """Every grid value and each draw's bounds through the scenario's own checks (which run
    the nodes' parameter tables): a range a node would refuse is refused here, by key."""
    from evie_bringup.runners.scenario import scenario_from_mapping

    axes = {**spec.grid, **{k: d.extremes for k, d in spec.draws.items()}}
    for key, values in axes.items():
        for value in values:
            try:
                scenario_from_mapping(apply(spec.base, {key: value}), spec.base_path)
            except BringupError as exc:
                raise CampaignError(f"{key} = {value!r}: {exc}") from None
            except (TypeError, ValueError) as exc:  # a value of the wrong type for a field
                raise CampaignError(f"{key} = {value!r}: {exc}") from None


def load_campaign(path: str | Path) -> CampaignSpec:
    """Load and check a campaign file (see the module docstring).

    Raises
    ------
    CampaignError
        One line naming the key: the file (missing, too big, not a regular file, aliases),
        an unknown key, a bad distribution, a value or bound a node or the scenario refuses.
    """
    from evie_bringup.runners.scenario import scenario_from_mapping
    from evie_ros_common.errors import FileRefusedError
    from evie_ros_common.files import read_yaml_file

    path = Path(path)
    try:
        raw = read_yaml_file(path, MAX_CAMPAIGN_BYTES, "campaign")
    except FileRefusedError as exc:
        raise CampaignError(str(exc)) from None
    if not isinstance(raw, dict):
        raise CampaignError(f"{path}: a campaign must be a YAML mapping")
    unknown = set(raw) - _TOP_KEYS
    if unknown:
        raise CampaignError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}")
    spec = _build(path, raw)
    if spec.n_runs > MAX_RUNS:
        raise CampaignError(f"{path}: {spec.n_runs:,} runs, more than {MAX_RUNS:,}")
    try:
        scenario_from_mapping(spec.base, spec.base_path)
    except BringupError as exc:
        raise CampaignError(f"set: {exc}") from None
    _check_values(spec)
    return spec


def _build(path: Path, raw: Mapping[str, Any]) -> CampaignSpec:
    """The spec of a campaign mapping: its base scenario read, its keys parsed."""
    from evie_bringup.errors import ScenarioError
    from evie_bringup.runners.scenario import MAX_SCENARIO_BYTES
    from evie_ros_common.errors import FileRefusedError
    from evie_ros_common.files import read_yaml_file

    for key in ("name", "scenario"):
        if not isinstance(raw.get(key), str) or not raw[key]:
            raise CampaignError(f"{key}: a campaign needs a '{key}' string")
    base_path = (path.resolve().parent / raw["scenario"]).resolve()
    try:
        base = read_yaml_file(base_path, MAX_SCENARIO_BYTES, "scenario")
    except (FileRefusedError, ScenarioError) as exc:
        raise CampaignError(f"scenario: {exc}") from None
    if not isinstance(base, dict):
        raise CampaignError(f"scenario: {base_path} is not a scenario mapping")
    seed, runs = raw.get("seed", 0), raw.get("runs", 1)
    for key, value in (("seed", seed), ("runs", runs)):
        if isinstance(value, bool) or not isinstance(value, int) or value < (key == "runs"):
            raise CampaignError(f"{key}: must be an integer >= {int(key == 'runs')}, got "
                                f"{value!r}")
    sections = {k: raw.get(k) or {} for k in ("set", "grid", "draws")}
    for key, section in sections.items():
        if not isinstance(section, dict):
            raise CampaignError(f"{key}: must be a mapping of keys")
        for name in section:
            _check_key(str(name), base, fixed=key == "set")
    for key, values in sections["grid"].items():
        if not isinstance(values, list) or not values:
            raise CampaignError(f"grid.{key}: must be a non-empty list of values")
    both = set(sections["grid"]) & set(sections["draws"])
    if both:
        raise CampaignError(f"{', '.join(sorted(both))}: in both grid and draws")
    return CampaignSpec(
        name=raw["name"], path=path, base=apply(base, sections["set"]), base_path=base_path,
        seed=seed, runs_per_point=runs,
        grid={k: tuple(v) for k, v in sections["grid"].items()},
        draws={k: _distribution(k, v) for k, v in sections["draws"].items()})
