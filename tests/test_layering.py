"""The package layering the code relies on: the protocol core needs no power-system code."""

import ast
import functools
import graphlib
import importlib
import inspect
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import extods.protocol


def modules_loaded_by(names: list[str]) -> list[str]:
    """Every module in ``sys.modules`` after importing ``names`` in a fresh interpreter."""
    code = (
        "import importlib, json, sys\n"
        f"for name in {names!r}:\n"
        "    importlib.import_module(name)\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_protocol_modules_import_nothing_of_model_or_feeder():
    """Importing every ``extods.protocol.*`` module in a fresh interpreter loads no ``extods.model`` or
    ``extods.feeder`` module (an agent in another language reads the payload with the QP section alone)."""
    names = sorted(m.name for m in pkgutil.iter_modules(extods.protocol.__path__, "extods.protocol."))
    assert "extods.protocol.area_config" in names and "extods.protocol.coordinator" in names
    loaded = modules_loaded_by(names)
    assert set(names) <= set(loaded)
    bad = [m for m in loaded if m.split(".")[:2] in (["extods", "model"], ["extods", "feeder"])]
    assert bad == []


def test_protocol_modules_read_no_clock_of_their_own():
    """Time comes from the drivers (``now``, the Tcc ``perf_counter``): no protocol module holds the
    ``time`` module or one of its clocks, so a simulated run and a live one time the core the same way."""
    import importlib
    import time

    for info in pkgutil.iter_modules(extods.protocol.__path__, "extods.protocol."):
        module = importlib.import_module(info.name)
        held = [k for k, v in vars(module).items() if v is time or getattr(v, "__module__", None) == "time"]
        assert held == [], f"{info.name} holds {held}"


# -- the whole package's import graph ----------------------------------------------------------------
# Layers from the bottom: a module imports its own package or a package of a lower layer, never one of
# its own layer or above. ``extods`` itself (``__version__``) is the bottom.
LAYERS: tuple[tuple[str, ...], ...] = (  # docs/architecture.md "The layers" states the same table
    ("errors", "solver"),
    ("feeder", "wire", "clock", "admm", "policy", "impairment"),
    ("model", "partition", "aladin"),
    ("protocol",),
    ("area",),
    ("case",),
    ("results", "plots", "observe"),
    ("sim", "net", "operation"),
    ("runtime", "experiments"),
    ("cli",),
)
SRC = Path(extods.__file__).parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@functools.cache
def _own_imports() -> dict[str, list[tuple[str, tuple[str, ...]]]]:
    """Per module of extods: (imported extods module, names taken from it) of every import statement, at module
    level or in a function, ``if TYPE_CHECKING:`` blocks left out (they do not run)."""
    modules = {_module_name(p): p for p in SRC.rglob("*.py")}
    out: dict[str, list[tuple[str, tuple[str, ...]]]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                and "TYPE_CHECKING" in ast.unparse(node.test) for n in ast.walk(node)}
        found: list[tuple[str, tuple[str, ...]]] = []
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            if isinstance(node, ast.Import):
                found += [(a.name, ()) for a in node.names if a.name.split(".")[0] == "extods"]
            elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "extods":
                for a in node.names:  # ``from extods.cli import signals`` imports the module extods.cli.signals
                    sub = f"{node.module}.{a.name}"
                    found.append((sub, ()) if sub in modules else (node.module, (a.name,)))
        out[name] = [(m, names) for m, names in found if m != name]
    return out


def _package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_the_import_graph_has_no_circles():
    graph = {m: {t for t, _ in imports} - {m} for m, imports in _own_imports().items()}
    try:
        tuple(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as exc:
        raise AssertionError(f"import circle: {' -> '.join(exc.args[1])}") from None


def test_no_module_imports_a_package_of_its_own_layer_or_above():
    layer = {pkg: i for i, pkgs in enumerate(LAYERS) for pkg in pkgs}
    packages = {p.name for p in SRC.iterdir() if (p / "__init__.py").is_file()}
    assert packages == set(layer), f"LAYERS lists {sorted(set(layer) ^ packages)} wrongly"
    upward = []
    for module, imports in _own_imports().items():
        here = _package(module)
        for target, _ in imports:
            there = _package(target)
            if here and there and there != here and layer[there] >= layer[here]:
                upward.append(f"{module} -> {target}")
    assert upward == []


def test_the_package_root_holds_packages_only():
    loose = sorted(p.name for p in SRC.glob("*.py") if p.name not in ("__init__.py", "__main__.py"))
    assert loose == []


def test_no_module_imports_another_modules_underscore_names():
    bad = []
    for module, imports in _own_imports().items():
        for target, names in imports:
            bad += [f"{module}: {target}.{n}" for n in names if n.startswith("_") and not n.startswith("__")]
    assert bad == []


def test_every_error_class_derives_from_extods_error():
    """Every error a person can fix; warnings aside, and a RuntimeError (a bug, e.g. PhaseError: it keeps its
    traceback instead of the CLI's one line)."""
    from extods.errors import ExtodsError

    names = sorted(_module_name(p) for p in SRC.rglob("*.py") if "class " in p.read_text(encoding="utf-8"))
    bad = []
    for name in names:  # in this process: the suite has imported most of them already (a fresh one took 4-12 s)
        module = importlib.import_module(name)
        bad += [f"{name}.{n}" for n, c in vars(module).items() if inspect.isclass(c) and c.__module__ == name
                and issubclass(c, Exception) and not issubclass(c, (ExtodsError, Warning, RuntimeError))]
    assert bad == []
    assert issubclass(ExtodsError, Exception)


def test_the_agent_compute_side_imports_no_server_library():
    """``extods.area`` (payload and worker) runs on the agent: no cvxpy, scikit-learn, networkx, OpenDSS or
    matplotlib is loaded by importing it (in a fresh interpreter)."""
    import extods.area

    names = sorted(m.name for m in pkgutil.iter_modules(extods.area.__path__, "extods.area."))
    assert "extods.area.payload" in names and "extods.area.worker" in names
    loaded = modules_loaded_by(names)
    assert set(names) <= set(loaded)
    heavy = {m.split(".")[0] for m in loaded} & {"cvxpy", "sklearn", "networkx", "opendssdirect", "matplotlib"}
    assert heavy == set()
