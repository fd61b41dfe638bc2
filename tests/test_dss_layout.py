"""The shape of the OpenDSS package ``extods.feeder.dss``: its modules import one another without circles,
read none of one another's underscore names, keep every function under 100 lines, and a reader exists
for every element kind the importer reads (and the old module names still give the same objects)."""

from __future__ import annotations

import ast
from pathlib import Path

import extods.feeder.dss as dss_package

PACKAGE = Path(dss_package.__file__).parent
PREFIX = "extods.feeder.dss."


def _modules() -> dict[str, ast.Module]:
    return {p.stem: ast.parse(p.read_text(encoding="utf-8")) for p in sorted(PACKAGE.glob("*.py"))}


def _package_imports(tree: ast.Module) -> list[tuple[str, list[str]]]:
    """(module of the package, names) of every ``from extods.feeder.dss.X import ...`` in ``tree``."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith(PREFIX):
            out.append((node.module.removeprefix(PREFIX), [a.name for a in node.names]))
    return out


def test_the_package_modules_import_one_another_without_circles():
    graph = {name: {m for m, _ in _package_imports(tree)} for name, tree in _modules().items()}
    assert "importer" in graph and "readers" in graph and "export" in graph
    done: set[str] = set()

    def visit(name: str, path: tuple[str, ...]) -> None:
        assert name not in path, f"import circle {' -> '.join((*path, name))}"
        if name in done:
            return
        for dep in graph.get(name, ()):
            visit(dep, (*path, name))
        done.add(name)

    for name in graph:
        visit(name, ())


def test_no_module_reads_another_modules_underscore_names():
    for name, tree in _modules().items():
        for module, names in _package_imports(tree):
            assert not [n for n in names if n.startswith("_")], f"{name} imports {names} from {module}"
        imported = {a.asname or a.name for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names}
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in imported:
                assert not (node.attr.startswith("_") and not node.attr.startswith("__")), f"{name}: {node.attr}"


def test_no_function_of_the_package_is_over_100_lines():
    long = [
        f"{name}.{node.name}: {node.end_lineno - node.lineno + 1} lines"
        for name, tree in _modules().items()
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.end_lineno - node.lineno + 1 > 100
    ]
    assert long == []


def test_every_element_kind_has_one_reader_and_the_old_names_give_the_same_objects():
    from extods.feeder import dss_export, dss_import, dss_script, dss_solve
    from extods.feeder.dss import export, importer, readers, script, solve

    for cls in ("vsource", "line", "transformer", "load", "capacitor", "reactor", "pvsystem", "generator", "storage"):
        reader = readers.READERS[cls]
        assert reader.__module__.startswith(PREFIX + "read_"), (cls, reader.__module__)
    assert readers.READERS["energymeter"] is readers.skip
    assert len(export.WRITERS) == len(set(export.WRITERS))
    assert dss_import.import_dss is importer.import_dss
    assert dss_export.export_dss is export.export_dss
    assert dss_solve.solve_dss is solve.solve_dss
    assert dss_script.run_snapshot is script.run_snapshot
