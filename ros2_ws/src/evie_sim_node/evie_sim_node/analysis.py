"""Equilibria, stability, and the paper's linear, pseudo-linear and venturi-parabola models."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm
from scipy.optimize import brentq

from evie_model.plant import Plant
from evie_model.plant_params import PlantParams
from evie_sim_node.errors import ParameterError

__all__ = [
    "Equilibrium",
    "LinearModel",
    "VenturiFit",
    "static_force",
    "equilibria",
    "stable_equilibrium",
    "linearise",
    "pseudo_linear",
    "rms_velocity",
    "venturi_parabola_fit",
    "venturi_fit",
    "regime",
    "classify_push_response",
]


def _plant(params: PlantParams | Plant) -> Plant:
    return params if isinstance(params, Plant) else Plant(params)


def static_force(
    params: PlantParams | Plant, h: float | np.ndarray, voltage: float,
    net_weight: float | None = None,
) -> np.ndarray:
    """Net static force ``F(h) = -W_net + T(V) + Fg(h, V)`` [N] (w = 0, no contact, h >= 0)."""
    plant = _plant(params)
    wn = plant.net_weight if net_weight is None else net_weight
    v = plant.voltage(voltage)
    return plant.thrust(v) + plant.ground.force(np.maximum(h, 0.0), v) - wn


def fallback_voltage_range(params: PlantParams | Plant) -> tuple[float, float]:
    """The pump voltages [V] that keep this plant on its film with nobody controlling it, for
    W_net +/- 30 % (``evie_ros_common.safety.fallback_voltage_range``), with the plant's own
    cushion ``1 + phi(0)`` and fountain ``max 1 + phi(h)`` beyond the suction minimum
    (``phi = Fg / T`` at 12 V: every family scales with the thrust)."""
    from evie_ros_common.safety import fallback_voltage_range as rule

    plant = _plant(params)
    v = plant.voltage(12.0)
    t = float(plant.thrust(v))
    h = np.linspace(0.0, 0.2, 4001)
    phi = np.asarray(plant.ground.force(h, v), dtype=float) / t
    beyond = phi[int(np.argmin(phi)):]
    return rule(plant.net_weight, t / float(v) ** 2, cushion=1.0 + float(phi[0]),
                fountain=1.0 + float(max(0.0, beyond.max())))


@dataclass(frozen=True)
class Equilibrium:
    """A rest point of the heave dynamics at constant voltage.

    Attributes
    ----------
    height : float
        h* [m] (negative: resting in contact, compressed by -h*).
    voltage : float
        V [V] (after limits).
    net_weight : float
        W_net [N].
    stable : bool
        True when the stiffness is positive (a restoring force: statically stable; with any
        damping it is then asymptotically stable).
    stiffness : float
        ``k = -dF/dh`` at h* [N/m].
    ground_force : float
        Fg(h*) [N].
    natural_frequency : float
        ``sqrt(k / Sz)`` [rad/s]; nan when unstable.
    linear_damping : float
        Linear part of the drag at h*, ``-dFd/dw`` at w = 0 [N s/m] (squeeze film).
    in_contact : bool
        True for the resting point on the surface (the net force presses the body down even
        at h = 0).
    """

    height: float
    voltage: float
    net_weight: float
    stable: bool
    stiffness: float
    ground_force: float
    natural_frequency: float
    linear_damping: float
    in_contact: bool = False

    @property
    def damping_ratio(self) -> float:
        """zeta = c / (2 sqrt(k Sz)) from the linear damping [-]; nan when unstable."""
        if not self.stable:
            return math.nan
        sz = self.stiffness / self.natural_frequency**2
        return self.linear_damping / (2.0 * math.sqrt(self.stiffness * sz))


def equilibria(
    params: PlantParams | Plant,
    voltage: float,
    net_weight: float | None = None,
    *,
    h_max: float = 0.2,
    n_grid: int = 4001,
) -> list[Equilibrium]:
    """All equilibria with 0 < h* < h_max at constant ``voltage``, nearest the surface first.

    Scans ``F(h) = -W_net + T + Fg(h, V)`` on a grid that is fine near the surface (square-root
    spacing), brackets every sign change and polishes it with Brent's method (xtol 1e-12 m).
    If F(0) < 0 the body rests in contact; that point (h* = F(0)/k_c < 0) is listed first.

    Parameters
    ----------
    params : PlantParams or Plant
        Plant (single parameter set).
    voltage : float
        Pump voltage [V].
    net_weight : float, optional
        W_net [N]; default the plant's.
    h_max : float
        Upper end of the search [m].
    n_grid : int
        Scan points.
    """
    plant = _plant(params)
    if plant.batch_size is not None:
        raise ParameterError("params", "equilibria needs a single parameter set")
    wn = float(plant.net_weight if net_weight is None else net_weight)
    v = float(plant.voltage(voltage))
    grid = h_max * np.linspace(0.0, 1.0, n_grid) ** 2

    def force(h: float) -> float:
        return float(static_force(plant, h, v, wn))

    values = static_force(plant, grid, v, wn)
    found: list[Equilibrium] = []
    if values[0] < 0.0:
        h_c = values[0] / float(plant.contact_stiffness)
        found.append(_equilibrium(plant, h_c, v, wn, stiffness=float(plant.contact_stiffness),
                                  in_contact=True))
    for i in np.nonzero(np.sign(values[:-1]) * np.sign(values[1:]) < 0.0)[0]:
        h = brentq(force, grid[i], grid[i + 1], xtol=1e-12, rtol=1e-12)
        found.append(_equilibrium(plant, h, v, wn))
    for i in np.nonzero(values[1:-1] == 0.0)[0]:
        found.append(_equilibrium(plant, float(grid[i + 1]), v, wn))
    return sorted(found, key=lambda e: e.height)


def _equilibrium(
    plant: Plant, h: float, v: float, wn: float, stiffness: float | None = None,
    in_contact: bool = False,
) -> Equilibrium:
    if stiffness is None:
        d = 1e-7
        lo, hi = max(h - d, 0.0), h + d
        stiffness = -float(
            (static_force(plant, hi, v, wn) - static_force(plant, lo, v, wn)) / (hi - lo)
        )
    sz = float(plant.sz)
    stable = stiffness > 0.0
    hp = max(h, 0.0)
    return Equilibrium(
        height=float(h),
        voltage=v,
        net_weight=wn,
        stable=bool(stable),
        stiffness=float(stiffness),
        ground_force=float(plant.ground.force(hp, v)),
        natural_frequency=math.sqrt(stiffness / sz) if stable else math.nan,
        linear_damping=float(plant.drag.linear_coefficient(hp)),
        in_contact=in_contact,
    )


def stable_equilibrium(
    params: PlantParams | Plant, voltage: float, net_weight: float | None = None
) -> Equilibrium:
    """The stable equilibrium nearest the surface off contact (the film riding point).

    Raises ParameterError when there is none (the body rests on the surface or escapes).
    """
    for eq in equilibria(params, voltage, net_weight):
        if eq.stable and not eq.in_contact:
            return eq
    raise ParameterError("net_weight", f"no stable equilibrium off the surface at {voltage} V")


@dataclass(frozen=True)
class LinearModel:
    """Continuous linear model about an equilibrium: ``dx/dt = A x + B u``, ``y = C x + D u``.

    States ``x = [dh (m), dw (m/s)]``, inputs ``u = [dV (V), dF_ext (N)]``, outputs
    ``y = [dh, dw]`` (deviations from the equilibrium).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    equilibrium: Equilibrium
    damping: float

    def initial_response(self, x0: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Free response ``x(t) = e^{A t} x0``; shape (2, len(t))."""
        x0 = np.asarray(x0, dtype=float)
        return np.stack([expm(self.A * ti) @ x0 for ti in np.asarray(t, dtype=float)], axis=1)

    def to_control(self):  # noqa: ANN201 - python-control is optional here
        """The model as a python-control StateSpace."""
        import control

        return control.ss(self.A, self.B, self.C, self.D)


def _linear(params: PlantParams | Plant, eq: Equilibrium, damping: float) -> LinearModel:
    plant = _plant(params)
    sz = float(plant.sz)
    v = eq.voltage
    hp = max(eq.height, 0.0)
    # dF/dV = 2 k_T V (1 + phi(h) A/A_ref) = 2 (T + Fg) / V
    dfdv = 0.0
    if v > 0.0:
        dfdv = 2.0 * (float(plant.k_thrust) * v * v + float(plant.ground.force(hp, v))) / v
    A = np.array([[0.0, 1.0], [-eq.stiffness / sz, -damping / sz]])
    B = np.array([[0.0, 0.0], [dfdv / sz, 1.0 / sz]])
    return LinearModel(A=A, B=B, C=np.eye(2), D=np.zeros((2, 2)), equilibrium=eq,
                       damping=float(damping))


def linearise(params: PlantParams | Plant, eq: Equilibrium) -> LinearModel:
    """The paper's linearisation at an equilibrium (eqs. 9-10): undamped.

    .. math::

        S_z \\ddot{\\delta h} = -k\\, \\delta h + \\frac{\\partial F}{\\partial V} \\delta V
                               + \\delta F_{ext}, \\qquad k = -\\frac{\\partial F}{\\partial h}

    The paper's drag is velocity-squared, whose derivative at w = 0 vanishes, so the
    linearisation keeps no damping at all: ``A = [[0, 1], [-k/Sz, 0]]``. (We drop the
    squeeze-film linear term as well, to be the paper's model; :func:`pseudo_linear` with
    ``w_rms = 0`` keeps it.) A stable point gives a pure oscillation at ``sqrt(k/Sz)``.
    """
    return _linear(params, eq, 0.0)


def pseudo_linear(params: PlantParams | Plant, eq: Equilibrium, w_rms: float) -> LinearModel:
    """The pseudo-linear model with RMS-velocity damping (eq. 11, our reading).

    The quadratic drag is replaced by a linear one whose coefficient uses the RMS heave
    velocity of the motion, ``Z_ww |w| w ~ Z_ww w_rms w``; the linear (squeeze-film) part of
    the drag at h* is kept:

    .. math:: S_z \\ddot{\\delta h} + (c_{lin}(h^*) + Z_{ww} w_{rms}) \\dot{\\delta h}
              + k\\, \\delta h = \\frac{\\partial F}{\\partial V} \\delta V + \\delta F_{ext}

    Parameters
    ----------
    w_rms : float
        RMS heave velocity [m/s] (e.g. :func:`rms_velocity` of a measured response).
    """
    if not (math.isfinite(w_rms) and w_rms >= 0.0):
        raise ParameterError("w_rms", f"must be finite and >= 0, got {w_rms}")
    plant = _plant(params)
    c = eq.linear_damping + float(plant.drag.quadratic_coefficient) * w_rms
    return _linear(plant, eq, c)


def rms_velocity(w: np.ndarray) -> float:
    """RMS of a velocity record [m/s]."""
    w = np.asarray(w, dtype=float)
    return float(np.sqrt(np.mean(w * w)))


@dataclass(frozen=True)
class VenturiFit:
    """Parabola through the venturi (suction) well: ``Fg ~ f_v + a (h - h_v)^2`` (eq. 7).

    Attributes
    ----------
    curvature : float
        a [N/m^2] (> 0 for a well).
    h_vertex : float
        h_v [m], height of strongest suction.
    f_vertex : float
        f_v [N], strongest suction (negative).
    h_range : tuple of float
        Fitted interval [m].
    rms_residual : float
        RMS fit error on the interval [N].
    """

    curvature: float
    h_vertex: float
    f_vertex: float
    h_range: tuple[float, float]
    rms_residual: float

    def __call__(self, h: float | np.ndarray) -> np.ndarray:
        """The fitted parabola at h [m]."""
        h = np.asarray(h, dtype=float)
        return self.f_vertex + self.curvature * (h - self.h_vertex) ** 2


def venturi_parabola_fit(
    h: np.ndarray, fg: np.ndarray, h_range: tuple[float, float] | None = None
) -> VenturiFit:
    """Least-squares parabola of Fg over the suction well (eq. 7, Fig. 11).

    Parameters
    ----------
    h, fg : ndarray
        Heights [m] and ground forces [N] (a sampled curve or measurements).
    h_range : (float, float), optional
        Interval to fit [m]. Default: the part of the well deeper than half the strongest
        suction (where a parabola is a fair model of it).
    """
    h = np.asarray(h, dtype=float)
    fg = np.asarray(fg, dtype=float)
    if h.shape != fg.shape or h.ndim != 1:
        raise ParameterError("h", "h and fg must be 1-D of equal length")
    if h_range is None:
        i_min = int(np.argmin(fg))
        if fg[i_min] >= 0.0:
            raise ParameterError("fg", "no suction (Fg < 0) in the data")
        deep = fg <= 0.5 * fg[i_min]
        lo = i_min
        while lo > 0 and deep[lo - 1]:
            lo -= 1
        hi = i_min
        while hi < h.size - 1 and deep[hi + 1]:
            hi += 1
        h_range = (float(h[lo]), float(h[hi]))
    mask = (h >= h_range[0]) & (h <= h_range[1])
    if np.count_nonzero(mask) < 3:
        raise ParameterError("h_range", f"fewer than 3 samples in {h_range}")
    c2, c1, c0 = np.polyfit(h[mask], fg[mask], 2)
    h_v = -c1 / (2.0 * c2)
    fit = VenturiFit(
        curvature=float(c2), h_vertex=float(h_v), f_vertex=float(c0 - c1 * c1 / (4.0 * c2)),
        h_range=(float(h_range[0]), float(h_range[1])), rms_residual=0.0,
    )
    resid = float(np.sqrt(np.mean((fit(h[mask]) - fg[mask]) ** 2)))
    return VenturiFit(fit.curvature, fit.h_vertex, fit.f_vertex, fit.h_range, resid)


def venturi_fit(
    params: PlantParams | Plant, voltage: float, h_max: float = 0.05, n: int = 2001
) -> VenturiFit:
    """:func:`venturi_parabola_fit` of the plant's own ground-force curve at ``voltage``."""
    plant = _plant(params)
    h = np.linspace(0.0, h_max, n)
    return venturi_parabola_fit(h, plant.ground.force(h, plant.voltage(voltage)))


def regime(fg: float, h: float, thrust: float) -> str:
    """Name of the ground-effect regime at gap h [m] with ground force fg [N].

    ``contact`` (h <= 0), ``free_stream`` (|Fg| below 1 % of the thrust), ``film``
    (repulsion, below the suction well), ``venturi`` (suction), ``fountain`` (repulsion
    beyond the well).
    """
    if h <= 0.0:
        return "contact"
    if abs(fg) < 0.01 * max(thrust, 1e-12):
        return "free_stream"
    if fg < 0.0:
        return "venturi"
    return "film" if h < 0.01 else "fountain"


def classify_push_response(
    t: np.ndarray,
    h: np.ndarray,
    t_release: float,
    h_stable: float,
    h_film_edge: float,
    h_unstable: float | None,
    amplitude: float = 5e-4,
) -> str:
    """Name the response to a push toward the surface (paper's Fig. 10), from the trajectory.

    Looking at the trajectory after the push ends (``t >= t_release``):

    - ``escape``: the body ends beyond the unstable equilibrium ``h_unstable``;
    - ``film``: it never rises above the film edge ``h_film_edge`` (the Fg = 0 crossing), i.e.
      it settles on the film without overshooting into the venturi region;
    - otherwise count the overshoots above ``h_stable + amplitude`` (local maxima; amplitude
      default 0.5 mm, ten times the gap sensor's accuracy, clearly visible):
      ``oscillation`` for three or more, ``bounce`` for one or two (it bounces into the
      venturi region and is sucked back), ``settle`` for none.
    """
    t = np.asarray(t, dtype=float)
    h = np.asarray(h, dtype=float)
    after = h[t >= t_release]
    if h_unstable is not None and after[-1] > h_unstable:
        return "escape"
    if after.max() < h_film_edge:
        return "film"
    peaks = (after[1:-1] > after[:-2]) & (after[1:-1] >= after[2:])
    big = np.count_nonzero(peaks & (after[1:-1] > h_stable + amplitude))
    if big >= 3:
        return "oscillation"
    return "bounce" if big >= 1 else "settle"
