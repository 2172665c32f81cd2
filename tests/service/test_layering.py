"""One source for each fact, and imports that run one way: checked over the source and the schemas."""

import ast
import dataclasses
import subprocess
import sys
from pathlib import Path

from clients.proto import reachcast_pb2 as pb
from model.info import ModelInfo, ReachableSet
from service.schemas import LimitsOut, ModelInfoOut
from service.settings import Settings

REPO = Path(__file__).resolve().parents[2]


def _package(path: Path) -> list[str]:
    """The dotted package a file's relative imports start from (``clients/proto/x.py`` -> clients.proto)."""
    return list(path.relative_to(REPO).with_suffix("").parts[:-1])


def imported_modules(path: Path) -> set[str]:
    """Every module a file imports, anywhere in it (function-level imports included): ``import a.b``,
    ``from a import b`` (as ``a`` and ``a.b``), relative imports resolved against the file's package, and
    ``importlib.import_module`` / ``__import__`` of a literal name."""
    return imported_modules_of(path.read_text(encoding="utf-8"), path)


def imported_modules_of(source: str, path: Path) -> set[str]:
    """``imported_modules`` of ``source`` as if it were the file at ``path``."""
    tree = ast.parse(source)
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            package = _package(path)
            base = package[:len(package) - node.level + 1] if node.level else []
            module = ".".join([*base, *([node.module] if node.module else [])])
            out |= {module} | {f"{module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Call) and _is_dynamic_import(node.func) and node.args and \
                isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
            out.add(node.args[0].value)
    return out


def _is_dynamic_import(func: ast.expr) -> bool:
    return (isinstance(func, ast.Name) and func.id in ("__import__", "import_module")) or (
        isinstance(func, ast.Attribute) and func.attr == "import_module")


def test_model_never_imports_service_or_clients():
    for path in (REPO / "model").rglob("*.py"):
        bad = {m for m in imported_modules(path) if m.split(".")[0] in ("service", "clients")}
        assert not bad, f"{path.relative_to(REPO)} imports {bad}"


def test_clients_never_import_service_or_model():
    """The clients install and run without the service or the model: their stubs live in clients.proto."""
    paths = sorted((REPO / "clients").rglob("*.py"))
    assert REPO / "clients" / "proto" / "reachcast_pb2_grpc.py" in paths
    for path in paths:
        bad = {m for m in imported_modules(path) if m.split(".")[0] in ("service", "model")}
        assert not bad, f"{path.relative_to(REPO)} imports {bad}"


BLOCK_SERVICE_AND_MODEL = """
import importlib, pkgutil, sys

class Absent:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("service", "model"):
            raise ModuleNotFoundError(f"No module named {name!r} (absent in this test)")

sys.meta_path.insert(0, Absent())
import clients
for module in pkgutil.walk_packages(clients.__path__, "clients."):
    importlib.import_module(module.name)
print("imported")
"""


def test_every_client_module_imports_with_service_and_model_absent():
    run = subprocess.run([sys.executable, "-c", BLOCK_SERVICE_AND_MODEL], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "imported", run.stderr


def test_the_import_finder_sees_every_kind_of_import():
    source = (
        "import os.path\n"
        "def late():\n"
        "    from service.schemas import ForecastRequest\n"
        "    import model.info as info\n"
        "    importlib.import_module('service.app')\n"
        "    __import__('model.loading')\n"
        "from . import client\n"
        "from ..model import forecaster\n")
    path = REPO / "clients" / "proto" / "example.py"  # only its place matters: nothing is written there
    found = imported_modules_of(source, path)
    assert {"os.path", "service.schemas", "model.info", "service.app", "model.loading", "clients.proto.client",
            "clients.model.forecaster"} <= found


def test_the_package_never_imports_the_tests_or_the_scripts():
    for room in ("model", "service", "clients"):
        for path in (REPO / room).rglob("*.py"):
            bad = {m for m in imported_modules(path) if m.split(".")[0] in ("tests", "scripts")}
            assert not bad, f"{path.relative_to(REPO)} imports {bad}"


def test_model_info_response_is_made_from_the_dataclass():
    names = [f.name for f in dataclasses.fields(ModelInfo)]
    assert list(ModelInfoOut.model_fields) == [*names, "limits"]
    for f in dataclasses.fields(ModelInfo):
        assert ModelInfoOut.model_fields[f.name].description == f.metadata["doc"], f.name


def test_the_proto_has_every_field_of_the_response_and_no_other():
    assert set(pb.ModelInfoResponse.DESCRIPTOR.fields_by_name) == set(ModelInfoOut.model_fields)
    assert set(pb.ReachableSet.DESCRIPTOR.fields_by_name) == {f.name for f in dataclasses.fields(ReachableSet)}
    assert set(pb.Limits.DESCRIPTOR.fields_by_name) == set(LimitsOut.model_fields)


def test_every_limit_is_a_setting():
    assert set(LimitsOut.model_fields) <= set(Settings.model_fields)
