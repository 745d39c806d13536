"""Scenario validation and overrides, the dataset loader's checks, and the docs' key tables."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from fgnav.errors import DataError
from fgnav.measurements import load_dataset, save_dataset
from fgnav.scenario import (
    SCENARIO_DIR,
    ScenarioError,
    load_scenario,
    parse_override,
    scenario_from_dict,
    scenario_to_toml,
)


@pytest.mark.parametrize("name", ["thesis_8sats", "thesis_6sats", "thesis_3sats", "thesis_1sat",
                                  "quick"])
def test_shipped_scenarios_load(name):
    s = load_scenario(name)
    expected = {"thesis_8sats": 8, "thesis_6sats": 6, "thesis_3sats": 3, "thesis_1sat": 1}
    assert s.gnss.host_visible == expected.get(name, 8)
    assert s.swarm.wingmen == 9 and s.imu.rate_hz == 100.0 and s.uwb.rate_hz == 10.0
    assert s.uwb.nlos_links == (2, 7) and s.uwb.nlos_error_m == (40.0, 60.0)
    assert s.duration_s == (120.0 if name == "quick" else 3600.0)


# Keys the thesis' experiments set, each with a valid value other than its default.
THESIS_KEYS = {
    "duration_s": ("200", 200.0),
    "seed": ("7", 7),
    "swarm.wingmen": ("12", 12),
    "imu.rate_hz": ("200", 200.0),
    "gnss.host_visible": ("3", 3),
    "gnss.wingman_visible": ("6", 6),
    "uwb.rate_hz": ("20", 20.0),
    "uwb.sigma_m": ("0.3", 0.3),
    "uwb.nlos_links": ("[1, 3]", (1, 3)),
    "uwb.nlos_error_m": ("[10, 20]", (10.0, 20.0)),
    "uwb.nlos_duration_s": ("[2, 5]", (2.0, 5.0)),
}


def _get(s, key):
    for part in key.split("."):
        s = getattr(s, part)
    return s


@pytest.mark.parametrize("key", THESIS_KEYS)
def test_thesis_keys_can_be_set_and_round_trip(key):
    """Each key the thesis' experiments vary exists, is applied by ``--set`` and survives the
    TOML copy a dataset stores."""
    text, value = THESIS_KEYS[key]
    assert _get(load_scenario("quick"), key) != value  # the override must change something
    s = load_scenario("quick", [f"{key}={text}"])
    assert _get(s, key) == value
    assert _get(scenario_from_dict(tomllib.loads(scenario_to_toml(s))), key) == value


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("uwb.sigmaa_m=0.1", "uwb.sigmaa_m"),
        ("bogus=1", "bogus"),
        ("uwb.sigma_m=-0.1", "uwb.sigma_m"),
        ("uwb.sigma_m=true", "uwb.sigma_m"),
        ("uwb.nlos_links=10", "uwb.nlos_links"),
        ("uwb.nlos_links=[5, 3]", "uwb.nlos_links"),
        ("uwb.nlos_links=2.5", "uwb.nlos_links"),
        ("gnss.host_visible=37", "gnss.host_visible"),
        ("gnss.wingman_visible=-1", "gnss.wingman_visible"),
        ("duration_s=0", "duration_s"),
        ("duration_s=-5", "duration_s"),
        ("swarm.wingmen=0", "swarm.wingmen"),
        ("imu.rate_hz=nan", "imu.rate_hz"),
        ("uwb.nlos_error_per=always", "uwb.nlos_error_per"),
        ("uwb=3", "uwb"),
        ("uwb.rate_hz=30", "uwb.rate_hz"),
    ],
)
def test_bad_values_are_refused_with_the_key(override, key):
    with pytest.raises(ScenarioError) as info:
        load_scenario("quick", [override])
    assert info.value.key == key
    assert key in str(info.value)


def test_override_parsing():
    assert parse_override("a.b=3") == ("a.b", 3)
    assert parse_override("a=[1, 2]") == ("a", [1, 2])
    assert parse_override("a=event") == ("a", "event")
    assert parse_override('a="x y"') == ("a", "x y")
    with pytest.raises(ScenarioError):
        parse_override("novalue")


def test_overrides_seed_duration_and_round_trip():
    s = load_scenario("thesis_3sats", ["uwb.nlos_links=4", "gnss.wingman_visible=6"], seed=5,
                      duration_s=30.0)
    assert s.uwb.nlos_links == (4, 4) and s.gnss.wingman_visible == 6
    assert s.seed == 5 and s.duration_s == 30.0
    assert scenario_from_dict(tomllib.loads(scenario_to_toml(s))) == s


def test_malformed_toml_is_a_scenario_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("duration_s = = 3\n")
    with pytest.raises(ScenarioError, match="malformed TOML"):
        load_scenario(p)


def test_dataset_loader_checks_shapes(tmp_path, quick_ds):
    p = save_dataset(quick_ds, tmp_path / "q.npz")
    with np.load(p, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["uwb_range_m"] = arrays["uwb_range_m"][:, :-1]
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(DataError, match="uwb_range_m"):
        load_dataset(bad)
    del arrays["uwb_range_m"]
    np.savez(bad, **arrays)
    with pytest.raises(DataError, match="missing array 'uwb_range_m'"):
        load_dataset(bad)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError):
        load_dataset(tmp_path / "junk.npz")


def test_scenario_files_are_in_the_package():
    assert (SCENARIO_DIR / "thesis_8sats.toml").is_file()


def test_dataset_doc_lists_every_array():
    from pathlib import Path

    from fgnav.measurements import MEASUREMENT_ARRAYS, SPEC_FIELDS, TRUTH_ARRAYS

    doc = (Path(__file__).resolve().parents[2] / "docs" / "dataset.md").read_text()
    for name, (shape, _) in {**MEASUREMENT_ARRAYS, **TRUTH_ARRAYS}.items():
        assert f"`{name}` | ({shape})" in doc, name
    for name in SPEC_FIELDS:
        assert f"`spec_{name}`" in doc, name


def test_readme_lists_every_scenario_key():
    import dataclasses
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    rows = {line.split("|")[1].strip().strip("`"): line for line in readme.splitlines()
            if line.startswith("| `")}
    s = scenario_from_dict({})
    for f in dataclasses.fields(s):
        sec = getattr(s, f.name)
        if dataclasses.is_dataclass(sec):
            assert f.name in rows, f"README's scenario-key table has no `{f.name}` row"
            for g in dataclasses.fields(sec):
                assert f"`{g.name}`" in rows[f.name], f"{f.name}.{g.name} missing in README"


@pytest.mark.parametrize("name", sorted(p.stem for p in SCENARIO_DIR.glob("sweep_*.toml")))
def test_shipped_sweep_grids_load(name):
    from fgnav.sweep.grid import expand_tasks, load_grid

    spec = load_grid(SCENARIO_DIR / f"{name}.toml")
    tasks = expand_tasks(spec)  # every grid point x seed loaded as a scenario
    assert len(tasks) == len(spec.points()) * len(spec.seeds)
