"""The package's layers (docs/design.md, Layout): each subpackage imports only its own layer and
the ones below it, and no modules import each other in a loop. Read from the source's imports
(those inside functions too), so a lazy import that runs upward fails here as well."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "colmap_cd"
# Lowest first: a module may import its own layer and those before it.
LAYERS = ("base", "kernel", "db", "colmap", "stages", "tools", "api", "cli")
BASE = {"colmap_cd", "colmap_cd.errors", "colmap_cd.options", "colmap_cd.formats", "colmap_cd.registry",
        "colmap_cd.config", "colmap_cd.sql"}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> str:
    if module in BASE:
        return "base"
    if module in ("colmap_cd.api", "colmap_cd.cli"):
        return module.split(".")[1]
    return module.split(".")[1]


def _imports() -> dict[str, set[str]]:
    """{module: the colmap_cd modules it imports}, every import statement of its source."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    found = {}
    for name, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                base = node.module
                for alias in node.names:
                    full = f"{base}.{alias.name}"
                    targets.add(full if full in modules else base)
            elif isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
        found[name] = {t for t in targets if t.split(".")[0] == "colmap_cd" and t != name}
    return found


def test_every_layer_is_known():
    assert {_layer(m) for m in _imports()} <= set(LAYERS)


def test_no_module_imports_a_higher_layer():
    upward = sorted(f"{m} -> {t}" for m, targets in _imports().items() for t in targets
                    if LAYERS.index(_layer(t)) > LAYERS.index(_layer(m)))
    assert not upward, upward


def test_no_import_cycle():
    graph = _imports()
    state, cycles = {}, []

    def visit(node, path):
        state[node] = "open"
        for nxt in graph.get(node, ()):
            if state.get(nxt) == "open":
                cycles.append(path[path.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = "done"

    for node in graph:
        if node not in state:
            visit(node, [node])
    # The package's face imports nothing of its own; a subpackage importing its parent is no loop.
    cycles = [c for c in cycles if not all(c[i + 1].startswith(c[i] + ".") or c[i].startswith(c[i + 1] + ".")
                                           for i in range(len(c) - 1))]
    assert not cycles, cycles


@pytest.mark.parametrize("module", ["colmap_cd.kernel.guided", "colmap_cd.kernel.change_masks",
                                    "colmap_cd.tools.compare"])
def test_the_kernel_and_compare_load_no_workspace_or_database(module):
    code = (f"import sys, {module}; "
            "print(sorted(m for m in sys.modules if m.startswith(('colmap_cd.db', 'colmap_cd.colmap', "
            "'colmap_cd.stages'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


WRITE = re.compile(r"\b(?:INSERT(?: OR (?:REPLACE|IGNORE))? INTO|UPDATE|DELETE FROM) (?:main\.)?(cd_\w+|cameras|images|"
                   r"keypoints|descriptors|rigs|rig_sensors|frames|frame_data)\b")


def test_each_table_has_one_writer():
    """The SQL that writes a table lives in one module (the store core writes cd_meta and cd_runs,
    and clears result sets by their declarations, which name no table in SQL text)."""
    writers = {}
    for path in PACKAGE.rglob("*.py"):
        for table in WRITE.findall(path.read_text()):
            writers.setdefault(table, set()).add(_module_name(path))
    assert writers["cd_pairs"] == {"colmap_cd.stages.pairs"}
    assert writers["cd_queries"] == {"colmap_cd.stages.queries"}
    shared = {t: sorted(m) for t, m in writers.items() if len(m) > 1}
    assert not shared, shared
