"""The compiled extensions: each source is built by setup.py, and an unbuilt checkout says so."""

import ast

import pytest

import drakehand
from tests.conftest import PROJECT_ROOT


def test_every_extension_source_is_built_by_setup():
    tree = ast.parse((PROJECT_ROOT / "setup.py").read_text())
    (names,) = [ast.literal_eval(node.value) for node in ast.walk(tree)
                if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "EXTENSIONS" for t in node.targets)]
    sources = {p.relative_to(PROJECT_ROOT).with_suffix("").as_posix().replace("/", ".")
               for p in (PROJECT_ROOT / "drakehand").rglob("*.pyx")}
    assert sources and set(names) == sources


def test_a_checkout_without_its_built_extensions_says_what_to_do(tmp_path, monkeypatch):
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "_kernel.pyx").write_text("")
    monkeypatch.setattr(drakehand, "__file__", str(tmp_path / "__init__.py"))
    with pytest.raises(ImportError, match=r"_kernel is not built .* run `pip install -e \.`"):
        drakehand._check_compiled_extensions()
    (tmp_path / "model" / "_kernel.cpython-311-x86_64-linux-gnu.so").write_text("")
    (tmp_path / "model" / "_kernel.abi3.so").write_text("")
    drakehand._check_compiled_extensions()  # built: no error
