"""``get_params`` / ``set_params`` of the scikit-learn estimator contract, shared by cdmpm's estimators."""

from __future__ import annotations

from .errors import ParameterError


class ParamsMixin:
    """Estimators list their keyword arguments in ``_PARAMS``; ``__init__`` stores them unchanged."""

    _PARAMS: tuple[str, ...] = ()

    def get_params(self, deep: bool = True) -> dict:
        return {name: getattr(self, name) for name in self._PARAMS}

    def set_params(self, **params):
        for name, value in params.items():
            if name not in self._PARAMS:
                raise ParameterError(f"unknown parameter {name!r} for {type(self).__name__}")
            setattr(self, name, value)
        return self
