"""Each package's ``__init__`` names its public API, imported lazily from the one module of each."""

import importlib
import pkgutil
import subprocess
import sys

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
