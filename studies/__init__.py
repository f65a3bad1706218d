"""The studies: cached nodes run on processes or dask, and the tables and figures they write.

Each study is a module run as ``python -m studies.NAME``. The names below are the public
API for extending them, each imported from its module when first asked for::

    from studies import FilteredMethod, register_method, run_own_study
"""

import importlib

_PUBLIC = {
    "StudyProfile": "studies.profiles", "Node": "studies.nodes",
    "Scope": "studies.methods", "TrainedMethod": "studies.methods",
    "FilteredMethod": "studies.methods", "register_method": "studies.methods",
    "METHODS": "studies.methods", "run_study": "studies.runner",
    "run_own_study": "studies.command",
    "Curve": "studies.frontier", "register_curve": "studies.frontier",
}  # fmt: skip
__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return [*globals(), *__all__]
