"""The house's rules (docs/architecture.md), checked on the source, statically.

Data flows node → wire → ingest → filter bank → skeleton → publishers/recorder → API; the
dependency arrows point one way.  Every import counts, including those inside functions.
"""

import ast
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

LONG_FILE_LINES = 600


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            # ``from server import live`` imports server.live
            names.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level:
            names.add("<relative import>")
    return names


def _modules(package: str):
    return sorted((ROOT / package).rglob("*.py"))


def _offenders(files, forbidden, allowed=()):
    bad = []
    for f in files:
        for name in sorted(_imports(f)):
            if any(name == a or name.startswith(a + ".") for a in allowed):
                continue
            if any(name == p or name.startswith(p + ".") for p in forbidden):
                bad.append(f"{f.relative_to(ROOT)} imports {name}")
    return bad


def test_no_relative_imports():
    files = [f for p in ("estimators", "skeleton", "server", "api", "clients") for f in _modules(p)]
    assert [str(f.relative_to(ROOT)) for f in files if "<relative import>" in _imports(f)] == []


# --- the core packages -------------------------------------------------------------------------
@pytest.mark.parametrize("package", ["estimators", "skeleton"])
def test_core_packages_import_neither_server_nor_api_nor_zenoh(package):
    assert _offenders(_modules(package), ["server", "api", "clients", "zenoh"]) == []


def test_estimators_do_not_depend_on_the_skeleton():
    assert _offenders(_modules("estimators"), ["skeleton"]) == []


def test_the_scalar_filter_takes_nothing_shared_from_the_bank():
    """What the scalar reference and the bank share lives in ``estimators.common``: ``ekf.py``
    imports nothing of ``bank.py`` at module level.  (Its default compiled backend is one
    ``FilterBank`` instance, which the bank hands over when it is imported.)"""
    tree = ast.parse((ROOT / "estimators" / "ekf.py").read_text())
    top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
    names = {a.name for n in top if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module for n in top if isinstance(n, ast.ImportFrom) and n.module}
    assert not any(n == "estimators.bank" or n.startswith("estimators.bank.") for n in names)
    assert "estimators.common" in names


def test_evaluation_tools_are_not_used_by_the_estimators_themselves():
    files = [f for f in _modules("estimators") if "evaluation" not in f.parts]
    assert _offenders(files, ["estimators.evaluation"]) == []


# --- server: protocol ← live;  protocol ← session ← offline ← commands -----------------------
def test_protocol_imports_nothing_else_of_the_server():
    files = _modules("server/protocol")
    assert files
    assert _offenders(files, ["server", "api", "estimators", "skeleton"], allowed=["server.protocol"]) == []


def test_the_live_path_knows_no_session_files_offline_tools_cli_or_api():
    files = _modules("server/live")
    assert files
    assert _offenders(files, ["server.session", "server.offline", "server.commands", "server.cli", "api"]) == []


def test_session_files_know_no_live_path_offline_tools_cli_api_or_zenoh():
    files = _modules("server/session")
    assert files
    assert _offenders(files, ["server.live", "server.offline", "server.commands", "server.cli", "api",
                              "zenoh"]) == []


def test_offline_tools_know_no_live_path_cli_or_api():
    files = _modules("server/offline")
    assert files
    assert _offenders(files, ["server.live", "server.commands", "server.cli", "api"]) == []


def test_the_surface_the_api_sees_is_narrow():
    files = [ROOT / "server" / "interface.py", ROOT / "server" / "schemas.py"]
    assert _offenders(files, ["server", "api", "zenoh", "estimators"],
                      allowed=["server.interface", "server.schemas", "server.protocol.keys"]) == []


def test_nothing_below_the_cli_imports_the_cli():
    files = [f for f in _modules("server") if "commands" not in f.parts and f.name != "cli.py"]
    files += _modules("api") + _modules("clients") + _modules("estimators") + _modules("skeleton")
    assert _offenders(files, ["server.commands", "server.cli"]) == []


def test_only_the_command_modules_of_server_import_api():
    files = [f for f in _modules("server") if "commands" not in f.parts and f.name != "cli.py"]
    assert _offenders(files, ["api"]) == []


def test_server_has_no_loose_modules_but_its_surface_and_cli():
    loose = sorted(p.name for p in (ROOT / "server").glob("*.py"))
    assert loose == ["__init__.py", "cli.py", "interface.py", "schemas.py"]


# --- api and clients -----------------------------------------------------------------------------
def test_api_reads_the_server_only_through_its_narrow_interface():
    bad = _offenders(_modules("api"), ["server"],
                     allowed=["server.interface", "server.schemas", "server.protocol.keys"])
    assert bad == []
    assert _offenders(_modules("api"), ["estimators", "skeleton", "zenoh"]) == []


def test_nodes_use_only_the_protocol_of_the_server():
    files = [f for f in _modules("clients") if "python" not in f.parts]
    assert files
    assert _offenders(files, ["server", "api"], allowed=["server.protocol"]) == []


def test_the_python_client_imports_nothing_of_the_server():
    files = sorted((ROOT / "clients" / "python").rglob("*.py"))
    assert files
    assert _offenders(files, ["server", "api", "estimators", "skeleton", "clients.node"]) == []


# --- files stay one job each; the repository is self-contained ------------------------------------
def test_long_files_say_why_in_their_docstring():
    long = []
    for p in ("estimators", "skeleton", "server", "api", "clients"):
        for f in _modules(p):
            n = len(f.read_text().splitlines())
            if n > LONG_FILE_LINES:
                doc = ast.get_docstring(ast.parse(f.read_text())) or ""
                if "Long file:" not in doc:
                    long.append(f"{f.relative_to(ROOT)}: {n} lines, no 'Long file:' reason in its docstring")
    assert long == []


# Outside the repository only the BROAD data (tests and benchmarks read it, skipping where it
# is absent) and the zenoh-pico release source (the C node's default build input) are named.
_OUTSIDE = re.compile(r"DESIGN\.md|STYLE\.md|ECOSYSTEM\.md|DEVELOPERS\.md|shared/seed|\.\./shared/(?!data/broad|vendor)")


def _tracked_text_files():
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip(f"not a git checkout: {out.stderr.strip()}")
    for name in out.stdout.splitlines():
        path = ROOT / name
        if path.suffix in {".bin", ".png", ".jpg", ".mcap"} or not path.is_file():
            continue
        if name == "tests/test_layering.py":
            continue
        try:
            yield name, path.read_text()
        except UnicodeDecodeError:
            continue


def test_no_file_cites_a_path_outside_the_repository():
    bad = [f"{name}:{i}: {line.strip()[:100]}"
           for name, text in _tracked_text_files()
           for i, line in enumerate(text.splitlines(), 1) if _OUTSIDE.search(line)]
    assert bad == []


def test_no_import_cycles_between_modules():
    """No module imports, even lazily, a module that imports it back (directly or around a loop)."""
    files = [f for p in ("estimators", "skeleton", "server", "api", "clients") for f in _modules(p)]
    name_of = {".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): f for f in files}
    graph = {}
    for name, f in name_of.items():
        deps = set()
        for imp in _imports(f):
            while imp and imp not in name_of:
                imp = imp.rpartition(".")[0]
            if imp and imp != name and not name.startswith(imp + ".") and not name_of[imp].name == "__init__.py":
                deps.add(imp)
        graph[name] = deps
    cycles, state = [], {}

    def visit(node, stack):
        state[node] = 1
        stack.append(node)
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                cycles.append(" -> ".join(stack[stack.index(dep):] + [dep]))
            elif dep not in state:
                visit(dep, stack)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    assert cycles == []
