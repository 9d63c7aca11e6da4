"""The dependency arrows point one way (docs/architecture.md): checked on the source, statically."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _modules(package: str):
    return sorted((ROOT / package).rglob("*.py"))


def _offenders(files, forbidden):
    bad = []
    for f in files:
        for name in _imports(f):
            if any(name == p or name.startswith(p + ".") for p in forbidden):
                bad.append(f"{f.relative_to(ROOT)} imports {name}")
    return bad


@pytest.mark.parametrize("package", ["estimators", "skeleton"])
def test_core_packages_import_neither_server_nor_api_nor_zenoh(package):
    assert _offenders(_modules(package), ["server", "api", "clients", "zenoh"]) == []


def test_estimators_do_not_depend_on_the_skeleton():
    assert _offenders(_modules("estimators"), ["skeleton"]) == []


def test_only_the_command_modules_of_server_import_api():
    files = [f for f in _modules("server") if "commands" not in f.parts and f.name != "cli.py"]
    assert _offenders(files, ["api"]) == []


def test_api_reads_the_server_only_through_its_narrow_interface():
    allowed = {"server.interface", "server.schemas", "server.protocol.keys"}
    bad = [
        f"{f.relative_to(ROOT)} imports {name}"
        for f in _modules("api")
        for name in _imports(f)
        if (name == "server" or name.startswith("server.")) and name not in allowed
    ]
    assert bad == []
    assert _offenders(_modules("api"), ["estimators", "zenoh"]) == []


def test_the_python_client_imports_nothing_of_the_server():
    files = sorted((ROOT / "clients" / "python").rglob("*.py"))
    assert files
    assert _offenders(files, ["server", "api", "estimators", "skeleton"]) == []
