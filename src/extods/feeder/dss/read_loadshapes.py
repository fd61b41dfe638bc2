"""The load shapes an element refers to (daily / yearly / duty), read from the engine once each."""

from __future__ import annotations

from extods.feeder.dss.engine import query, sig6
from extods.feeder.dss.raw import ReadContext
from extods.feeder.model import LoadShape


def read_shapes(ctx: ReadContext, element: str, daily: str, yearly: str, duty: str) -> dict[str, str | None]:
    """The element's daily/yearly/duty load shapes (read into ``raw.loadshapes`` once each)."""
    out: dict[str, str | None] = {}
    for key, name in (("daily", daily), ("yearly", yearly), ("duty", duty)):
        name = (name or "").strip().lower()
        out[key] = read_loadshape(ctx, element, name) if name else None
    return out


def read_loadshape(ctx: ReadContext, element: str, name: str) -> str:
    """Read Loadshape ``name`` from the engine (points rounded to 6 significant digits); returns the name."""
    if name in ctx.raw.loadshapes:
        return name
    dss = ctx.dss
    dss.LoadShape.Name(name)
    if dss.LoadShape.Name().lower() != name:
        raise ctx.error(element, f"refers to load shape {name!r}, which the engine does not have")
    npts = int(dss.LoadShape.Npts())
    mult = [sig6(v) for v in dss.LoadShape.PMult()]
    if npts <= 0 or len(mult) != npts:
        raise ctx.error(element, f"load shape {name!r} has {len(mult)} multipliers for npts={npts}")
    qmult = [sig6(v) for v in dss.LoadShape.QMult()]
    if npts == 1 and not query(dss, f"loadshape.{name}.qmult").strip():
        qmult = []  # a shape without qmult reads back as [0.0] too: the engine says whether it has one
    interval_s = float(dss.LoadShape.SInterval())
    hour = None
    if interval_s <= 0:
        hour = [float(v) for v in dss.LoadShape.TimeArray()]
        if len(hour) != npts:
            raise ctx.error(element, f"load shape {name!r} has {len(hour)} hours for npts={npts}")
    ctx.raw.loadshapes[name] = LoadShape(
        name=name,
        interval_s=interval_s if interval_s > 0 else None,
        hour=hour,
        mult=mult,
        qmult=qmult if len(qmult) == npts else None,
        use_actual=bool(dss.LoadShape.UseActual()),
    )
    return name
