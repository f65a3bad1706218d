"""The studies: cached nodes run on processes or dask, and the tables and figures they write.

Each study is a module run as ``python -m studies.NAME``. The names below are the public
API for extending them, each imported from its module when first asked for::

    from studies import FilteredMethod, register_method, run_own_study
"""

from solvers import lazy_exports

_PUBLIC = {
    "StudyProfile": "studies.profiles", "Node": "studies.nodes",
    "Scope": "studies.methods", "TrainedMethod": "studies.methods",
    "FilteredMethod": "studies.methods", "register_method": "studies.methods",
    "METHODS": "studies.methods", "run_study": "studies.runner",
    "run_own_study": "studies.command",
    "Curve": "studies.frontier", "register_curve": "studies.frontier",
}  # fmt: skip
__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = lazy_exports(__name__, _PUBLIC)
