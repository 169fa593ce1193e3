"""``get_params`` / ``set_params`` of the scikit-learn estimator contract, shared by cdmpm's estimators."""

from __future__ import annotations

import copy

from .errors import ParameterError


class ParamsMixin:
    """Estimators list their keyword arguments in ``_PARAMS``; ``__init__`` stores them unchanged.

    A composite lists its parts in ``_PARTS``: parameter name -> ``effective(value)``, the part (or dict of parts
    by key) that the value stands for (``None`` standing for the default). ``get_params(deep=True)`` then adds
    ``name__param`` (or ``name__key__param`` for a dict of parts), and ``set_params`` takes those names.
    """

    _PARAMS: tuple[str, ...] = ()
    _PARTS: dict = {}

    def get_params(self, deep: bool = True) -> dict:
        out = {name: getattr(self, name) for name in self._PARAMS}
        if deep:
            for name, effective in self._PARTS.items():
                part = effective(out[name])
                if isinstance(part, dict):
                    for key, sub in part.items():
                        out.update({f"{name}__{key}__{k}": v for k, v in sub.get_params().items()})
                else:
                    out.update({f"{name}__{k}": v for k, v in part.get_params().items()})
        return out

    def set_params(self, **params):
        for name, value in params.items():
            head, _, rest = name.partition("__")
            if rest and head in self._PARTS:
                self._set_part(head, rest, value, name)
            elif name in self._PARAMS:
                setattr(self, name, value)
            else:
                raise ParameterError(f"unknown parameter {name!r} for {type(self).__name__}")
        return self

    def _set_part(self, head: str, rest: str, value, name: str) -> None:
        part = copy.deepcopy(self._PARTS[head](getattr(self, head)))
        if isinstance(part, dict):
            key, _, param = rest.partition("__")
            if key not in part or not param:
                raise ParameterError(f"unknown parameter {name!r}: use {head}__<key>__<name>, keys {tuple(part)}")
            part[key].set_params(**{param: value})
        else:
            part.set_params(**{rest: value})
        setattr(self, head, part)
