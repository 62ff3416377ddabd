"""Validated physical parameters of the EVIE vertical plant (PlantParams), loadable from YAML."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from evie_model.errors import ParameterError
from evie_ros_common.errors import ParameterValueError
from evie_ros_common.param_table import Param, coerce
from evie_ros_common.robot import K_THRUST

__all__ = [
    "PlantParams",
    "FIELDS",
    "plant_parameter_table",
    "DRAG_MODELS",
    "GROUND_FORCE_FAMILIES",
    "DEFAULT_PLATE_AREA",
    "param_value",
]

#: Drag model names accepted by ``PlantParams.drag_model`` (see drag.py).
DRAG_MODELS = ("squeeze_quadratic", "linear", "quadratic", "mixed")
#: Ground-force family names accepted by ``PlantParams.ground_force`` (see ground_force.py).
GROUND_FORCE_FAMILIES = ("jet", "forward", "table")
#: Area of the default 200 x 120 mm elliptic plate [m^2] (pi/4 * L * W, about 0.0189).
DEFAULT_PLATE_AREA = math.pi / 4.0 * 0.200 * 0.120

@dataclass(frozen=True)
class PlantParams:
    """Parameters of ``Sz dw/dt = -W_net + Fj(V) + Fg(h, V) + Fd(h, w) + F_c + F_ext``.

    All SI. Defaults are docs/design.md's estimated defaults. Validated at construction: a bad
    value raises :class:`~evie_model.errors.ParameterError` naming the field and the rule.

    Attributes
    ----------
    mass : float
        Moving (dry) mass [kg]; 0.30.
    added_mass : float
        Heave added mass of the elliptic disc [kg]; 1.18.
    plate_length, plate_width : float
        Axes of the flat elliptic bottom plate [m]; 0.200 x 0.120. Plate area
        ``A = pi/4 L W``.
    reference_area : float
        Plate area at which the ground-force shape phi(h) (or the table) was defined [m^2];
        Fg scales with ``A / reference_area``. Default: the default plate's area.
    k_thrust : float
        Pump thrust coefficient k_T [N/V^2] in ``T = k_T V^2``; 2.43e-3 (T = 0.35 N at 12 V).
    v_ref : float
        Reference voltage [V] of the ground-force curves; 12.
    v_min, v_max : float
        Pump voltage limits [V]; 0 and 15. Applied voltages are clipped to them.
    net_weight : float
        W_net = weight - buoyancy [N], positive toward the surface. Default 0.56 N, i.e.
        beta = W_net / T(12 V) = 1.6 (rides on the film at about 1.46 mm).
    drag_model : str
        One of ``squeeze_quadratic`` (default), ``linear``, ``quadratic``, ``mixed``.
    drag_linear : float
        Linear drag coefficient Z_w [N s/m] of the ``linear`` and ``mixed`` models; 1.0.
    drag_quadratic : float
        Quadratic drag coefficient Z_ww [N s^2/m^2]; 11.3 (flat plate broadside, Cd about 1.2).
    squeeze_c0 : float
        Squeeze-film coefficient c0 [N s m^2] in ``-c0 / (h + hc)^3 w``; 1.5e-7.
    squeeze_hc : float
        Squeeze-film gap offset hc [m] (skid clearance, keeps the film finite at contact);
        5e-4.
    ground_force : str
        Ground-force family: ``jet`` (default analytic), ``forward`` (forward motion),
        ``table`` (CSV of h, Fg at ``table_voltage``).
    gf_pc, gf_lp : float
        Pressure-cushion amplitude Pc [-] (2.0) and decay length lp [m] (2.5e-3).
    gf_s, gf_ls : float
        Suction amplitude S [-] (1.0) and length ls [m] (6e-3).
    gf_ff, gf_hf, gf_wf : float
        Fountain bump amplitude Ff [-] (0.15), centre hf [m] (45e-3) and width wf [m] (15e-3).
    roughness : float
        Surface roughness factor eps_r [-]; 0 = smooth (the paper's rough plate: 0.008).
    roughness_ref : float
        Roughness at which the modifier gain is defined [-]; 0.008.
    roughness_gain, roughness_h, roughness_w : float
        Modifier ``Mr = 1 + gain (eps_r/ref) tanh((h_r - h) / w_r)``: gain 0.25 [-],
        h_r 8e-3 [m], w_r 4e-3 [m].
    forward_speed : float
        Forward speed U [m/s] of the ``forward`` family; 0.5.
    forward_speed_ref, forward_zero_crossing : float
        At ``forward_speed_ref`` [m/s] (0.5) the ``forward`` family's film/suction zero
        crossing sits at ``forward_zero_crossing`` [m] (1.5e-3, the paper's Fig. 2).
    ground_force_table : str
        CSV path of the ``table`` family (columns ``h`` [m], ``fg`` [N]); "" when unused.
    table_voltage : float
        Pump voltage [V] at which the table was measured; 12.
    contact_stiffness, contact_damping : float
        Spring-damper below h = 0 (and past the travel limit): k_c [N/m] 5e4, c_c [N s/m] 200.
        It only pushes (never pulls the body onto the surface).
    travel_limit : float or None
        Rig travel limit [m] (a stop like the contact, about 0.05 on the paper's rig); None =
        free body.
    """

    mass: float = 0.30
    added_mass: float = 1.18
    plate_length: float = 0.200
    plate_width: float = 0.120
    reference_area: float = DEFAULT_PLATE_AREA
    k_thrust: float = K_THRUST
    v_ref: float = 12.0
    v_min: float = 0.0
    v_max: float = 15.0
    net_weight: float = 0.56
    drag_model: str = "squeeze_quadratic"
    drag_linear: float = 1.0
    drag_quadratic: float = 11.3
    squeeze_c0: float = 1.5e-7
    squeeze_hc: float = 5e-4
    ground_force: str = "jet"
    gf_pc: float = 2.0
    gf_lp: float = 2.5e-3
    gf_s: float = 1.0
    gf_ls: float = 6e-3
    gf_ff: float = 0.15
    gf_hf: float = 45e-3
    gf_wf: float = 15e-3
    roughness: float = 0.0
    roughness_ref: float = 0.008
    roughness_gain: float = 0.25
    roughness_h: float = 8e-3
    roughness_w: float = 4e-3
    forward_speed: float = 0.5
    forward_speed_ref: float = 0.5
    forward_zero_crossing: float = 1.5e-3
    ground_force_table: str = ""
    table_voltage: float = 12.0
    contact_stiffness: float = 5e4
    contact_damping: float = 200.0
    travel_limit: float | None = None

    # ------------------------------------------------------------------ validation
    def __post_init__(self) -> None:
        # Every field through the node's own table (param_table.coerce: the one validator).
        table = plant_parameter_table()
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "travel_limit" and value is None:
                continue
            try:
                value = coerce(f.name, table[f.name], value)
            except ParameterValueError as exc:
                raise ParameterError(f.name, exc.reason) from None
            if f.name == "travel_limit" and value <= 0.0:
                raise ParameterError(f.name, f"must be > 0 (None for no limit), got {value:g}")
            object.__setattr__(self, f.name, value)
        if self.v_max <= self.v_min:
            raise ParameterError(
                "v_max", f"must be > v_min ({self.v_min}), got {self.v_max}"
            )
        if self.ground_force == "table" and not self.ground_force_table:
            raise ParameterError(
                "ground_force_table", "is required (a CSV path) when ground_force is 'table'"
            )

    # ------------------------------------------------------------------ derived
    @property
    def sz(self) -> float:
        """Heave inertia Sz = mass + added mass [kg]."""
        return self.mass + self.added_mass

    @property
    def plate_area(self) -> float:
        """Elliptic plate area ``pi/4 L W`` [m^2]."""
        return math.pi / 4.0 * self.plate_length * self.plate_width

    @property
    def area_ratio(self) -> float:
        """Ground-force scale ``plate_area / reference_area`` [-]."""
        return self.plate_area / self.reference_area

    def thrust(self, voltage: float) -> float:
        """Jet thrust ``T = k_T V^2`` [N] at ``voltage`` [V], after the voltage limits."""
        v = min(max(float(voltage), self.v_min), self.v_max)
        return self.k_thrust * v * v

    def beta(self, voltage: float | None = None) -> float:
        """Weight ratio ``beta = W_net / T(V)`` [-] at ``voltage`` (default ``v_ref``)."""
        return self.net_weight / self.thrust(self.v_ref if voltage is None else voltage)

    # ------------------------------------------------------------------ construction
    def replace(self, **changes: Any) -> PlantParams:
        """A copy with ``changes`` applied (validated like the constructor)."""
        _check_names(changes)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of all fields (YAML-friendly)."""
        return dataclasses.asdict(self)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of all fields, in declaration order."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PlantParams:
        """Build from a flat mapping; unknown keys raise ParameterError naming the key.

        ``travel_limit`` of 0 (or None) means no travel limit, as in the node's YAML.
        """
        data = dict(data)
        _check_names(data)
        if data.get("travel_limit") in (0, 0.0):
            data["travel_limit"] = None
        return cls(**data)

    @classmethod
    def from_yaml(cls, path: str | Path) -> PlantParams:
        """Load from YAML: a flat mapping of fields, or a ROS params file.

        In a ROS params file (``<node>: ros__parameters: {...}``) only keys that are
        PlantParams fields are taken (the node's own keys such as ``rate_hz`` are skipped);
        a flat file must contain fields only.
        """
        from evie_ros_common.errors import FileRefusedError
        from evie_ros_common.files import read_yaml_file

        try:  # a FIFO, a device, a huge file or an alias bomb is refused before parsing
            doc = read_yaml_file(path, MAX_PLANT_FILE_BYTES, "plant file")
        except FileRefusedError as exc:
            raise ParameterError("path", str(exc)) from None
        if doc is None:
            doc = {}
        if not isinstance(doc, dict):
            raise ParameterError("path", f"{path} must hold a mapping")
        ros = [v for v in doc.values() if isinstance(v, dict) and "ros__parameters" in v]
        if ros:
            params = ros[0]["ros__parameters"] or {}
            names = set(cls.field_names())
            return cls.from_dict({k: v for k, v in params.items() if k in names})
        return cls.from_dict(doc)


#: Largest plant parameter file [bytes]: a flat mapping of some 40 fields, or a node's params
#: file (config/sim.yaml is about 6 KiB).
MAX_PLANT_FILE_BYTES = 256 * 1024
_CHOICES = {"drag_model": DRAG_MODELS, "ground_force": GROUND_FORCE_FAMILIES}
#: Every field: its description (unit first) and the range a value must lie in. One source
#: for the validation, the simulator node's parameter descriptors (which any ROS client sees
#: and rclpy enforces) and the simulator's config/sim.yaml (a test checks that the file
#: agrees). The ranges bound what the fixed-step RK4 can integrate and a loop can survive
#: (net_weight 1e9 N diverged the integration), not what is plausible for one robot.
FIELDS: dict[str, tuple[str, tuple[float, float] | None]] = {
    "mass": ("[kg] moving mass", (1e-3, 100.0)),
    "added_mass": ("[kg] heave added mass", (0.0, 100.0)),
    "plate_length": ("[m] plate long axis", (1e-3, 10.0)),
    "plate_width": ("[m] plate short axis", (1e-3, 10.0)),
    "reference_area": ("[m^2] plate area at which the ground-force curve is defined",
                       (1e-6, 100.0)),
    "k_thrust": ("[N/V^2] pump thrust coefficient, T = k_T V^2", (1e-6, 1.0)),
    "v_ref": ("[V] reference voltage of the ground-force curves", (0.1, 1000.0)),
    "v_min": ("[V] lowest pump voltage (commands below are clamped)", (0.0, 1000.0)),
    "v_max": ("[V] highest pump voltage (commands above are clamped)", (0.0, 1000.0)),
    "net_weight": ("[N] weight minus buoyancy, positive toward the surface", (-100.0, 100.0)),
    "drag_model": ("drag law: " + " | ".join(DRAG_MODELS), None),
    "drag_linear": ("[N s/m] linear drag Z_w (linear, mixed)", (0.0, 1e4)),
    "drag_quadratic": ("[N s^2/m^2] quadratic drag Z_ww", (0.0, 1e5)),
    "squeeze_c0": ("[N s m^2] squeeze-film coefficient c0 in c0/(h+hc)^3", (0.0, 1e-3)),
    "squeeze_hc": ("[m] squeeze-film gap offset hc", (1e-6, 0.1)),
    "ground_force": ("ground-force family: " + " | ".join(GROUND_FORCE_FAMILIES), None),
    "gf_pc": ("[-] pressure-cushion amplitude Pc", (0.0, 100.0)),
    "gf_lp": ("[m] pressure-cushion decay length lp", (1e-5, 1.0)),
    "gf_s": ("[-] suction amplitude S", (0.0, 100.0)),
    "gf_ls": ("[m] suction length ls", (1e-5, 1.0)),
    "gf_ff": ("[-] fountain amplitude Ff", (0.0, 100.0)),
    "gf_hf": ("[m] fountain centre hf", (0.0, 1.0)),
    "gf_wf": ("[m] fountain width wf", (1e-5, 1.0)),
    "roughness": ("[-] surface roughness factor eps_r (0 smooth)", (0.0, 1.0)),
    "roughness_ref": ("[-] roughness at which roughness_gain is defined", (1e-6, 1.0)),
    "roughness_gain": ("[-] roughness modifier gain", (0.0, 10.0)),
    "roughness_h": ("[m] roughness modifier pivot height", (1e-5, 1.0)),
    "roughness_w": ("[m] roughness modifier width", (1e-5, 1.0)),
    "forward_speed": ("[m/s] forward speed (forward family)", (0.0, 20.0)),
    "forward_speed_ref": ("[m/s] speed at which forward_zero_crossing holds", (1e-3, 20.0)),
    "forward_zero_crossing": ("[m] film/suction zero crossing at forward_speed_ref",
                              (1e-5, 0.1)),
    "ground_force_table": ("CSV (h [m], fg [N]) of the table family", None),
    "table_voltage": ("[V] voltage at which the table was measured", (0.1, 1000.0)),
    "contact_stiffness": ("[N/m] contact spring below h = 0", (1.0, 1e8)),
    "contact_damping": ("[N s/m] contact damper below h = 0", (0.0, 1e6)),
    "travel_limit": ("[m] rig travel limit (a stop like the contact); 0 = none", (0.0, 10.0)),
}


def plant_parameter_table() -> dict[str, Param]:
    """The simulator node's plant parameters: :data:`FIELDS` with PlantParams' defaults
    (``travel_limit`` 0.0 for none: a ROS parameter cannot be None)."""
    if not _TABLE:
        defaults = {f.name: f.default for f in fields(PlantParams)}
        for name, (doc, bounds) in FIELDS.items():
            default = 0.0 if defaults[name] is None else defaults[name]
            _TABLE[name] = Param(default, doc, range=bounds, choices=_CHOICES.get(name, ()))
    return dict(_TABLE)


_TABLE: dict[str, Param] = {}  # built once, on first use


def _check_names(data: Mapping[str, Any]) -> None:
    names = set(PlantParams.field_names())
    for key in data:
        if key not in names:
            raise ParameterError(str(key), "is not a PlantParams field")


def param_value(params: PlantParams | Any, name: str) -> Any:
    """Field ``name`` of one PlantParams, or of a batch (sequence) of them.

    For a batch, numeric fields come back as a float array of shape (n,) so that the plant
    broadcasts over trajectories; text fields (model choices, table path) must agree across
    the batch and come back as the common value.
    """
    if isinstance(params, PlantParams):
        return getattr(params, name)
    values = [getattr(p, name) for p in params]
    if not values:
        raise ParameterError("params", "a batch needs at least one PlantParams")
    if isinstance(values[0], str) or any(v is None for v in values):
        if any(v != values[0] for v in values):
            got = sorted(set(map(str, values)))
            raise ParameterError(name, f"must be equal across a batch, got {got}")
        return values[0]
    import numpy as np

    return np.asarray(values, dtype=float)
