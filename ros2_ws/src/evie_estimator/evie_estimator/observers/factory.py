"""Which observer runs a model: the lifted observer, or the dictionary observer."""

from __future__ import annotations

from typing import Any

from evie_estimator.observers.gains import ObserverConfig
from evie_model.dictionary_model import DictionaryModel

__all__ = ["make_observer"]


def make_observer(model: Any, config: ObserverConfig | None = None) -> Any:
    """The observer core of ``model`` with the design ``config``.

    Returns
    -------
    evie_estimator.observers.dictionary_observer.DictionaryObserver
        For a ``DictionaryModel``.
    evie_estimator.observers.lifted_observer.LiftedObserver
        For a ``LiftedModel`` (its own form, or ``config.feedthrough``'s).
    """
    if isinstance(model, DictionaryModel):
        from evie_estimator.observers.dictionary_observer import DictionaryObserver

        return DictionaryObserver(model, config)
    from evie_estimator.observers.lifted_observer import LiftedObserver

    return LiftedObserver(model, config)
