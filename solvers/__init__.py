"""The optimisation layer: safety filters on a pair barrier, their QPs, exact Lie derivatives.

It reads a robot, its full system and a barrier through :mod:`solvers.protocols` and
imports nothing of cbfirl or studies. The names below are its public API, each imported
from its module when first asked for (so that ``import solvers.config`` stays light)::

    from solvers import SafetyFilter, FilterConfig, make_filter, lie_derivatives
"""

import importlib
import sys

_PUBLIC = {
    "ConfigError": "solvers.config", "UsageError": "solvers.config", "require": "solvers.config",
    "Robot": "solvers.protocols", "PairSystem": "solvers.protocols",
    "LinearPairSystem": "solvers.protocols", "PairBarrier": "solvers.protocols",
    "ObstacleModel": "solvers.obstacles", "OBSTACLE_MODELS": "solvers.obstacles",
    "lie_derivatives": "solvers.symbolic", "evaluate_batch": "solvers.symbolic",
    "Problem": "solvers.qp", "Solution": "solvers.qp", "make_backend": "solvers.qp",
    "register_backend": "solvers.qp", "available_backends": "solvers.qp",
    "SafetyFilter": "solvers.qp_filter", "FilterConfig": "solvers.qp_filter",
    "CBFQP": "solvers.cbf_qp",
    "PredictiveFilter": "solvers.predictive_filter",
    "PredictiveConfig": "solvers.predictive_filter",
    "Filter": "solvers.filters", "FilterInfo": "solvers.filters", "FILTERS": "solvers.filters",
    "register_filter": "solvers.filters", "make_filter": "solvers.filters",
    "dynamics_text": "solvers.inspect", "dependencies": "solvers.inspect",
    "search_counterexamples": "solvers.inspect",
}  # fmt: skip


def lazy_exports(package: str, public: dict[str, str]):
    """``__getattr__`` and ``__dir__`` of a package whose names are imported on first use.

    ``public`` maps each name to its module (PEP 562): each of the toolkit's packages
    names its API with them.
    """

    def __getattr__(name: str):
        if name in public:
            return getattr(importlib.import_module(public[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted({*vars(sys.modules[package]), *public})

    return __getattr__, __dir__


__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = lazy_exports(__name__, _PUBLIC)
