"""The package's public names: each is its module's object, loaded on first use, so that
``import waldo`` stays light (no torch)."""

import importlib
import subprocess
import sys

import pytest

import waldo


def test_every_public_name_is_its_modules_object():
    for name in waldo.__all__:
        module = importlib.import_module(waldo._EXPORTS[name])
        assert getattr(waldo, name) is getattr(module, name), name
    assert set(waldo.__all__) <= set(dir(waldo))


def test_an_unknown_name_is_an_attribute_error_naming_it():
    with pytest.raises(AttributeError, match="no attribute 'Estimatr'"):
        waldo.Estimatr  # noqa: B018


def test_importing_the_package_loads_no_torch():
    code = "import sys, waldo; assert 'torch' not in sys.modules, 'import waldo loaded torch'"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
