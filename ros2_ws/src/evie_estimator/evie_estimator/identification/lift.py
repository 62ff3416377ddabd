"""An identified N4SID model lifted to the model layer's output coordinates
(:func:`evie_model.lifted.lift`), carrying its operating point and noise covariances."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from evie_estimator.identification.n4sid import N4SIDResult
from evie_model.lifted import INPUTS, MAX_COND_C, MEASURED, OUTPUTS, LiftedModel, lift

__all__ = ["lift_identified"]


def lift_identified(
    result: N4SIDResult,
    *,
    dt: float,
    inputs: Sequence[str] = INPUTS,
    outputs: Sequence[str] = OUTPUTS,
    feedthrough: bool | None = None,
    fit: Mapping[str, float] | None = None,
    source: Mapping | None = None,
    measured: Sequence[str] = MEASURED,
    max_cond: float = MAX_COND_C,
) -> LiftedModel:
    """:func:`lift` an :class:`N4SIDResult`, carrying its operating point and Q, R, S.

    ``feedthrough`` defaults to whether the identification estimated D.
    """
    return lift(
        result.A, result.B, result.C, result.D, dt=dt, inputs=inputs, outputs=outputs,
        feedthrough=result.feedthrough if feedthrough is None else feedthrough,
        u0=result.u0, y0=result.y0, Q=result.Q, R=result.R, S=result.S, fit=fit,
        source=source, measured=measured, max_cond=max_cond,
    )
