"""Safety limits inside the declared ranges (no rclpy): values a node refuses at run time
because they would hurt the robot, unless its read-only ``allow_unsafe_limits`` says so.

A declared range says what a parameter can hold; a safety limit says what the robot
survives. The fallback voltages (the simulator's pump driver after a command timeout, the
controller's while its estimates are unusable) act with nobody controlling the robot. At the
voltage V, with thrust ``T = k_T V^2`` and W in [(1 - tol) W_net, (1 + tol) W_net],

    T  <  W_min / f      the robot cannot escape: the limit enforced,
    T  >  W_max / c      it rides its film rather than resting on the hull: the advice,

with ``f`` the largest ``1 + phi(h)`` beyond the film (the fountain bump: below W_min no
height away from the film holds the body) and ``c = 1 + phi(0)`` the film's cushion at
contact. A lower voltage only lets the robot settle on the hull (the pump off is the same),
a higher one can throw it off the film at the next push away (12 V did, to 240 mm, with a
+3 N push). docs/design.md's ground force gives c = 3.0 and f = 1.15; the simulator computes both
from its plant, the controller, which knows only its model, uses these.

A fallback left at ``auto`` (the default) is derived from the robot the node has, with the
thrust margin :data:`FALLBACK_THRUST_MARGIN` below the limit (:func:`derived_fallback`):

    V_auto = sqrt(1 - m) V_escape,      m = 0.2,

so ``k_T V_auto^2`` is 80 % of the largest thrust the limit allows. Why 20 %: the limit
already takes W_net within +/-30 %; what it does not take is the pump itself. Its k_T is
one figure for a pump whose thrust per V^2 varies with the unit, its inlet and its battery
(the model's k_T is the one in its file, or the robot's nominal one), and the driver's
voltage is not exact. With m = 0.2 a pump 25 % stronger than its k_T, or a voltage 11.8 %
above the one commanded, still cannot throw the robot off its film. A larger margin costs
the film: with docs/design.md's ground force the robot rides its film from
``V_film / V_escape = sqrt(1.3 f / (0.7 c)) = 0.84`` of the limit on, and
``sqrt(0.8) = 0.894`` keeps ``V_auto`` above that for every net weight.
"""

from __future__ import annotations

import math

from evie_ros_common.errors import ParameterValueError

__all__ = ["OVERRIDE", "WEIGHT_TOLERANCE", "CUSHION", "FOUNTAIN", "FALLBACK_THRUST_MARGIN",
           "fallback_voltage_range", "derived_fallback", "check_safe"]

#: The parameter (bool, read-only) that lets a node take values beyond its safety limits.
OVERRIDE = "allow_unsafe_limits"
#: Relative change of the net weight the fallback must survive (a buoyancy change, payload).
WEIGHT_TOLERANCE = 0.3
#: ``1 + phi(0)`` and the largest ``1 + phi(h)`` beyond the film of docs/design.md's ground force.
CUSHION = 3.0
FOUNTAIN = 1.15
#: Thrust margin of a derived (``auto``) fallback voltage below its safety limit (the module
#: docstring says why 20 %).
FALLBACK_THRUST_MARGIN = 0.2


def fallback_voltage_range(net_weight: float, k_thrust: float, *, cushion: float = CUSHION,
                           fountain: float = FOUNTAIN,
                           tolerance: float = WEIGHT_TOLERANCE) -> tuple[float, float]:
    """``(V_film, V_escape)`` [V] of the rule in the module docstring: from ``V_film`` on the
    robot rides its film, below ``V_escape`` it cannot escape (``V_film > V_escape`` when no
    voltage does both over the whole weight range).

    Parameters
    ----------
    net_weight : float
        W_net = weight - buoyancy [N], > 0.
    k_thrust : float
        k_T [N/V^2] in ``T = k_T V^2``, > 0.
    """
    if not (net_weight > 0 and k_thrust > 0 and cushion > 0 and fountain > 0):
        return (math.inf, -math.inf)
    lo = math.sqrt((1.0 + tolerance) * net_weight / (cushion * k_thrust))
    hi = math.sqrt((1.0 - tolerance) * net_weight / (fountain * k_thrust))
    return lo, hi


def derived_fallback(escape: float, v_max: float,
                     margin: float = FALLBACK_THRUST_MARGIN) -> float:
    """The ``auto`` fallback voltage [V]: ``sqrt(1 - margin) * escape``, at most ``v_max``,
    0 when no voltage is safe (``escape <= 0``: the limit then refuses every value).

    Parameters
    ----------
    escape : float
        The safety limit V_escape [V] (:func:`fallback_voltage_range`'s second value).
    v_max : float
        The highest voltage the pump takes [V].
    margin : float
        Fraction of the limit's thrust kept in reserve, in [0, 1).
    """
    if not 0.0 <= margin < 1.0:
        raise ValueError(f"margin must be in [0, 1), got {margin}")
    if not escape > 0.0:
        return 0.0
    return min(math.sqrt(1.0 - margin) * escape, v_max)


def check_safe(name: str, value: float, bounds: tuple[float, float], why: str,
               allowed: bool) -> str:
    """``""`` when ``value`` lies in ``bounds``; else one line saying so, returned when
    ``allowed`` (the override is set), raised otherwise.

    Raises
    ------
    ParameterValueError
        ``value`` outside ``bounds`` and not ``allowed``.
    """
    lo, hi = bounds
    if lo <= value <= hi:
        return ""
    line = (f"{name} = {value:g} is outside its safe range [{lo:.4g}, {hi:.4g}] ({why})")
    if not allowed:
        raise ParameterValueError(f"{line}; {OVERRIDE}: true (read-only, at start) allows it")
    return f"{line}; allowed by {OVERRIDE}"
