"""Feedback-only algorithms, one file each, selected by ``controller.algorithm``.

Every algorithm proposes candidate configurations and learns one bit per trial: "the candidate is
worse than the configuration kept so far". The controller core keeps or reverts; the algorithm
only chooses what to try next. To add one, write a module here with a subclass of ``Algorithm``
and list it in ``_BUILTIN``; third-party code can pass a dotted path ``package.module:Class``.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping

from ris_core.errors import ConfigError

from .base import Algorithm, AlgorithmContext

__all__ = ["Algorithm", "AlgorithmContext", "create_algorithm", "available_algorithms"]

_BUILTIN = {
    "algorithm1": "ris_controller.algorithms.algorithm1:Algorithm1",
    "codebook": "ris_controller.algorithms.codebook:CodebookAlgorithm",
    "random_max": "ris_controller.algorithms.random_max:RandomMax",
    "adaptive_partition": "ris_controller.algorithms.adaptive_partition:AdaptivePartition",
    "track": "ris_controller.algorithms.track:TrackAlgorithm",
    "predict": "ris_controller.algorithms.predict:PredictAlgorithm",
}


def available_algorithms() -> list[str]:
    return list(_BUILTIN)


def algorithm_class(name: str) -> type[Algorithm]:
    target = _BUILTIN.get(name, name)
    if ":" not in target:
        raise ConfigError(f"controller.algorithm: unknown algorithm {name!r} (built-in: {', '.join(_BUILTIN)})")
    mod, _, attr = target.partition(":")
    try:
        cls = getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"controller.algorithm: cannot load {target!r}: {exc}") from None
    if not (isinstance(cls, type) and issubclass(cls, Algorithm)):
        raise ConfigError(f"controller.algorithm: {target!r} is not an Algorithm subclass")
    return cls


def create_algorithm(name: str, context: AlgorithmContext, options: Mapping | None = None) -> Algorithm:
    return algorithm_class(name)(context, dict(options or {}))
