"""The package's named errors: one module, one base."""

import inspect

from evie_estimator import errors


def test_every_named_error_derives_from_the_package_base():
    classes = [getattr(errors, name) for name in errors.__all__]
    assert all(inspect.isclass(c) and issubclass(c, errors.EstimatorError) for c in classes)
    assert issubclass(errors.EstimatorError, ValueError)


def test_observer_errors_are_not_identification_errors():
    for cls in (errors.ObserverError, errors.ObserverModelError, errors.ObserverDesignError,
                errors.UnstableObserverError):
        assert not issubclass(cls, errors.IdentificationError)
