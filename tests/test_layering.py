"""The package layering the code relies on: the protocol core needs no power-system code."""

import json
import pkgutil
import subprocess
import sys

import extods.protocol


def test_protocol_modules_import_nothing_of_model_or_feeder():
    """Importing every ``extods.protocol.*`` module in a fresh interpreter loads no ``extods.model`` or
    ``extods.feeder`` module (an agent in another language reads the payload with the QP section alone)."""
    names = sorted(m.name for m in pkgutil.iter_modules(extods.protocol.__path__, "extods.protocol."))
    assert "extods.protocol.area_config" in names and "extods.protocol.coordinator" in names
    code = (
        "import importlib, json, sys\n"
        f"for name in {names!r}:\n"
        "    importlib.import_module(name)\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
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
