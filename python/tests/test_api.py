"""The public API is documented and the type stubs say what the extension really has."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import autoscaler
from autoscaler import _native

PACKAGE = Path(autoscaler.__file__).parent


def test_every_public_name_exists_and_has_a_docstring():
    for name in autoscaler.__all__:
        value = getattr(autoscaler, name)
        assert inspect.getdoc(value), name
    for name in ["extract", "info", "from_bytes"]:
        assert inspect.getdoc(getattr(autoscaler.Model, name)), name
    assert "GIL" in inspect.getdoc(autoscaler.Model.extract)
    assert (PACKAGE / "py.typed").is_file()


def _stub_names(tree: ast.Module):
    functions, classes = {}, {}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            functions[node.name] = node
        elif isinstance(node, ast.ClassDef):
            classes[node.name] = {
                n.name: n for n in node.body if isinstance(n, ast.FunctionDef)
            }
    return functions, classes


def _parameters(node: ast.FunctionDef):
    a = node.args
    names = [p.arg for p in a.posonlyargs + a.args + a.kwonlyargs]
    return [n for n in names if n != "self"]


def test_native_stubs_match_the_extension():
    tree = ast.parse((PACKAGE / "_native.pyi").read_text())
    functions, classes = _stub_names(tree)
    runtime = {
        name
        for name in dir(_native)
        if not name.startswith("__") and (inspect.isbuiltin(getattr(_native, name)) or inspect.isclass(getattr(_native, name)))
    }
    assert runtime == set(functions) | set(classes)
    for name, node in functions.items():
        signature = inspect.signature(getattr(_native, name))
        assert list(signature.parameters) == _parameters(node), name
    for cls, methods in classes.items():
        for name, node in methods.items():
            attribute = getattr(getattr(_native, cls), name)
            if isinstance(attribute, (property,)) or not callable(attribute) or name == "__init__":
                continue
            signature = inspect.signature(attribute)
            assert [p for p in signature.parameters if p != "self"] == _parameters(node), (cls, name)
