"""Each package's ``__init__`` names its public API, imported lazily from the one module of each."""

import ast
import importlib
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGES = ("solvers", "cbfirl", "studies")


@pytest.mark.parametrize("package", PACKAGES)
def test_every_public_name_is_its_modules_own(package):
    module = importlib.import_module(package)
    assert module.__all__ == sorted(set(module.__all__)) and module.__all__
    submodules = {m.name for m in pkgutil.iter_modules(module.__path__)}
    assert not submodules & set(module.__all__)  # a module's name would hide the object
    for name in module.__all__:
        home = importlib.import_module(module._PUBLIC[name])
        assert getattr(module, name) is getattr(home, name), name
    with pytest.raises(AttributeError, match="has no attribute 'no_such_name'"):
        module.no_such_name  # noqa: B018


@pytest.mark.parametrize("package", PACKAGES)
def test_importing_a_package_imports_none_of_its_modules(package):
    listed = f"sorted(m for m in sys.modules if m.startswith('{package}.'))"
    code = f"import sys, {package}; print({listed})"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


MAX_MODULE_LINES, MAX_FUNCTION_LINES = 600, 60
"""The sizes past which a module or a function is split along its seams."""


@pytest.mark.parametrize("package", PACKAGES)
def test_no_module_over_600_lines_and_no_function_over_60(package):
    root = Path(importlib.import_module(package).__file__).parent
    too_long = []
    for path in sorted(root.rglob("*.py")):
        text = path.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            too_long.append(f"{path.name}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    too_long.append(f"{path.name}:{node.lineno} {node.name}: {lines} lines")
    assert too_long == []
