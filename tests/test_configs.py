"""Every file under configs/ runs from a fresh clone: it loads, the files it names are committed, and every
case config's feeder partitions into the config's areas.

The feeder files are the committed ones (``feeders/*.json``, IEEE 9500 as ``feeders/ieee9500.json.gz``):
the test reads no folder outside the repository. IEEE 9500 is loaded and partitioned once (about 2.5 s).
"""

from __future__ import annotations

import gzip
import subprocess
import tomllib
from pathlib import Path

import pytest

from extods.case.config import CaseConfig, load_config
from extods.experiments.campaign import load_grid
from extods.feeder.model import FeederFormatError, load_feeder, save_feeder
from extods.impairment.impairment import load_impairment
from extods.operation.profiles import ProfileSource, read_profile_csv
from extods.partition import partition_feeder

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def _tracked(path: Path) -> bool:
    """True if git tracks ``path`` (a fresh clone has it); the repository is this checkout."""
    out = subprocess.run(["git", "ls-files", "--error-unmatch", str(path.resolve().relative_to(ROOT))],
                         cwd=ROOT, capture_output=True, text=True)
    return out.returncode == 0


def _is_campaign_grid(path: Path) -> bool:
    return "rtt_scales" in tomllib.loads(path.read_text(encoding="utf-8"))


def _all_config_files() -> list[Path]:
    return sorted(p for p in CONFIGS.rglob("*") if p.is_file())


def _case_configs() -> list[Path]:
    return [p for p in sorted(CONFIGS.glob("*.toml")) if not _is_campaign_grid(p)]


def test_every_file_under_configs_is_of_a_kind_this_test_loads():
    kinds = {p: ("impairment" if p.parent.name == "impairments" else "profile" if p.parent.name == "profiles"
                 else "grid" if p.suffix == ".toml" and _is_campaign_grid(p) else "case" if p.suffix == ".toml"
                 else None) for p in _all_config_files()}
    assert [p for p, kind in kinds.items() if kind is None] == []
    assert {"impairment", "profile", "grid", "case"} <= set(kinds.values())
    if (ROOT / ".git").exists():
        assert [p for p in kinds if not _tracked(p)] == [], "configs/ files a fresh clone would not have"


@pytest.mark.parametrize("path", _case_configs(), ids=lambda p: p.stem)
def test_every_case_config_loads_and_partitions_from_committed_files(path: Path):
    cfg: CaseConfig = load_config(path)
    if (ROOT / ".git").exists():
        assert _tracked(cfg.feeder_path), f"{path.name}: feeder {cfg.feeder} is not committed"
    feeder = cfg.load_case_feeder()
    part = cfg.partition
    partition = partition_feeder(feeder, part.areas, seed=part.seed, assignment=part.assignment,
                                 embedding=part.embedding, balance=part.balance)
    assert len(partition.areas) == part.areas
    assert sorted(b for area in partition.areas for b in area.buses) == sorted(b.name for b in feeder.buses)
    profiles = cfg.operation.profiles
    if profiles.csv is not None:
        source = ProfileSource(feeder, profiles, base_dir=cfg.base_dir, start=cfg.operation.start,
                               period_s=cfg.operation.period_s)
        inputs = source.inputs(cfg.operation.periods - 1)  # the day's last period has its row
        assert inputs is not None


def test_the_ieee9500_config_reads_the_committed_compressed_feeder():
    cfg = load_config(CONFIGS / "ieee9500_20area.toml")
    assert cfg.feeder_path.name == "ieee9500.json.gz" and cfg.feeder_path.is_file()
    assert cfg.feeder_path.stat().st_size < 1_000_000  # compressed: the JSON is 6.6 MB


@pytest.mark.parametrize("path", sorted((CONFIGS / "impairments").glob("*.toml")), ids=lambda p: p.stem)
def test_every_impairment_file_loads(path: Path):
    assert load_impairment(path).source == str(path)


def test_every_campaign_grid_and_profile_loads():
    grids = [p for p in sorted(CONFIGS.glob("*.toml")) if _is_campaign_grid(p)]
    assert grids
    for path in grids:
        grid = load_grid(path)
        assert grid.impairment_path().is_file()
    for path in sorted((CONFIGS / "profiles").glob("*.csv")):
        assert read_profile_csv(path) is not None


def test_a_gzip_feeder_file_loads_like_the_json_and_is_written_the_same_each_time(tmp_path):
    feeder = load_feeder(ROOT / "feeders" / "ieee13.json")
    first, second = tmp_path / "a.json.gz", tmp_path / "b.json.gz"
    save_feeder(feeder, first)
    save_feeder(feeder, second)
    assert first.read_bytes() == second.read_bytes()  # no time stamp in the gzip header
    assert gzip.decompress(first.read_bytes()) == (ROOT / "feeders" / "ieee13.json").read_bytes()
    assert load_feeder(first) == feeder


def test_a_damaged_or_plain_gzip_feeder_file_is_one_line(tmp_path):
    plain = tmp_path / "plain.json.gz"
    plain.write_bytes((ROOT / "feeders" / "ieee13.json").read_bytes())
    with pytest.raises(FeederFormatError, match=r"plain\.json\.gz: not gzip data") as exc:
        load_feeder(plain)
    assert "\n" not in str(exc.value)
    cut = tmp_path / "cut.json.gz"
    cut.write_bytes(gzip.compress(b'{"name": "x"}' * 100)[:40])
    with pytest.raises(FeederFormatError, match=r"cut\.json\.gz: damaged gzip data"):
        load_feeder(cut)



#: configs/*_day_band.toml: its day, the ``[opf]`` keys it adds, and its own ``[admm]`` (None: the day's)
BAND_DAYS = {
    "ieee123_5area_day_band.toml": ("ieee123_5area_day.toml", {"objective": "band", "band_margin_pu": 0.002},
                                    {"max_iter": 3000}),
    "smartds_4area_day_band.toml": ("smartds_4area_day.toml", {"objective": "band", "band_margin_pu": 0.001}, None),
}


@pytest.mark.parametrize("band_name", sorted(BAND_DAYS), ids=lambda n: n.removesuffix(".toml"))
def test_a_band_day_is_its_day_with_only_the_operator_settings_changed(band_name: str):
    """configs/*_day_band.toml (docs/operation.md, "Objectives over the day") keep their day's feeder, PV
    units and profiles: only the name, the objective, the margin and (IEEE 123) the ADMM differ."""
    day_name, opf_added, admm = BAND_DAYS[band_name]
    band = tomllib.loads((CONFIGS / band_name).read_text(encoding="utf-8"))
    day = tomllib.loads((CONFIGS / day_name).read_text(encoding="utf-8"))
    assert band.pop("name") == day.pop("name") + "_band"
    opf = band.pop("opf")
    assert {key: opf.pop(key) for key in opf_added} == opf_added
    assert opf == day.pop("opf")
    assert band.pop("admm") == (admm if admm is not None else day["admm"])
    day.pop("admm")
    assert band == day
    cfg = load_config(CONFIGS / band_name)
    assert (cfg.opf.objective, cfg.opf.band, cfg.opf.band_margin_pu) == ("band", "hard", opf_added["band_margin_pu"])
