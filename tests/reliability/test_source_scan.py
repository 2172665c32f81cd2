"""The shipped code never deserialises with pickle and never evaluates strings as code.

An AST scan of ``model/``, ``service/`` and ``clients/`` (so ``model.eval()`` on a torch module, or the
word "pickle" in a docstring, is not a finding). It fails on: importing pickle or a pickle-based loader,
``torch.load(...)`` without ``weights_only=True``, ``numpy.load(..., allow_pickle=True)``, the builtins
``eval``/``exec``/``compile``/``__import__``, and ``yaml.load`` (which can build arbitrary objects).
A second test plants each pattern in a snippet, so that a scanner which finds nothing cannot pass.
"""

from __future__ import annotations

import ast

import pytest

from tests.reliability.procs import REPO

PACKAGES = ("model", "service", "clients")
PICKLE_MODULES = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve", "marshal"}
CODE_BUILTINS = {"eval", "exec", "compile", "__import__"}


def _kwarg_true(call: ast.Call, name: str) -> bool:
    return any(k.arg == name and isinstance(k.value, ast.Constant) and k.value.value is True for k in call.keywords)


def _call_finding(node: ast.Call) -> str | None:
    func = ast.unparse(node.func)
    if isinstance(node.func, ast.Name) and func in CODE_BUILTINS:
        return f"{func}()"
    if func == "torch.load" or func.endswith(".torch.load"):
        return None if _kwarg_true(node, "weights_only") else "torch.load without weights_only=True"
    if func in ("np.load", "numpy.load") and _kwarg_true(node, "allow_pickle"):
        return "numpy.load with allow_pickle=True"
    if func in ("yaml.load", "yaml.unsafe_load"):
        return f"{func}()"
    if func.split(".")[0] in PICKLE_MODULES:
        return f"{func}()"
    return None


def findings(source: str, where: str) -> list[str]:
    """``where:line: what`` for every forbidden construct in ``source``."""
    out = []
    for node in ast.walk(ast.parse(source, filename=where)):
        if isinstance(node, ast.Import):
            names = [a.name.split(".")[0] for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [(node.module or "").split(".")[0]]
        else:
            names = []
        out += [f"{where}:{node.lineno}: imports {n}" for n in names if n in PICKLE_MODULES]
        if isinstance(node, ast.Call) and (what := _call_finding(node)):
            out.append(f"{where}:{node.lineno}: {what}")
    return out


def test_shipped_code_has_no_pickle_eval_or_exec():
    files = [p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))]
    assert len(files) > 20, "the scan found too few files to be looking in the right place"
    found = [f for p in files for f in findings(p.read_text(encoding="utf-8"), str(p.relative_to(REPO)))]
    assert found == []


@pytest.mark.parametrize("snippet", [
    "import pickle", "from pickle import loads", "import joblib", "import dill as d",
    "torch.load(path)", "torch.load(path, weights_only=False)", "x = torch.load(f, map_location='cpu')",
    "np.load(p, allow_pickle=True)", "eval('1 + 1')", "exec(code)", "compile(src, 'f', 'exec')",
    "__import__('os')", "yaml.load(text)", "pickle.loads(blob)",
])
def test_the_scanner_catches_each_pattern(snippet):
    assert findings(snippet, "planted.py"), snippet


@pytest.mark.parametrize("snippet", [
    "model.eval()", "torch.load(path, weights_only=True)", "np.load(p)", "'pickle'",
    "# never pickle", "safetensors.torch.load_file(path)", "json.loads(text)",
])
def test_the_scanner_lets_safe_code_pass(snippet):
    assert findings(snippet, "ok.py") == [], snippet


def test_checkpoints_are_read_with_safetensors_and_a_sha256_check():
    source = (REPO / "model" / "checkpoint.py").read_text(encoding="utf-8")
    assert "from safetensors.torch import load_file" in source
    assert "sha256_file(fpath) != entry[\"sha256\"]" in source  # checked before load_file reads a byte
    assert source.index("sha256_file(fpath) != entry") < source.index("return load_file(")
