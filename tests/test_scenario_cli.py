"""Scenario validation, overrides and the CLI's exit status 2 on configuration errors."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from fgnav.cli import main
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


def test_required_keys_exist():
    s = load_scenario("quick")
    for key in ("duration_s", "seed", "swarm.wingmen", "imu.rate_hz", "gnss.host_visible",
                "gnss.wingman_visible", "uwb.rate_hz", "uwb.sigma_m", "uwb.nlos_links",
                "uwb.nlos_error_m", "uwb.nlos_duration_s"):
        obj = s
        for part in key.split("."):
            obj = getattr(obj, part)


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
    import tomllib

    assert scenario_from_dict(tomllib.loads(scenario_to_toml(s))) == s


def test_malformed_toml_is_a_scenario_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("duration_s = = 3\n")
    with pytest.raises(ScenarioError, match="malformed TOML"):
        load_scenario(p)


def test_cli_exit_status_2_names_the_key(tmp_path, capsys):
    rc = main(["simulate", "quick", "--set", "uwb.sigma_m=-1", "-o", str(tmp_path / "x.npz")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "uwb.sigma_m" in err and "Traceback" not in err
    assert main(["simulate", "nosuchscenario", "-o", str(tmp_path / "x.npz")]) == 2
    assert not (tmp_path / "x.npz").exists()


def test_run_shorter_than_the_warmup_is_refused_up_front(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", "quick", "--duration", "30", "-q", "--no-figures", "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "duration_s" in err and "warm-up" in err and "Traceback" not in err
    assert not out.exists()


def test_cli_subprocess_no_traceback(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "fgnav.cli", "run", "quick", "--set", "gnss.host_visible=99"],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 2
    assert "gnss.host_visible" in r.stderr and "Traceback" not in r.stderr


def test_simulate_writes_loadable_dataset(tmp_path, capsys):
    out = tmp_path / "d.npz"
    assert main(["simulate", "quick", "--duration", "10", "--seed", "3", "-o", str(out)]) == 0
    with np.load(out, allow_pickle=False) as z:
        assert "scenario_toml" in z.files and z["imu_gyro_radps"].shape == (10, 1001, 3)
    ds = load_dataset(out)
    assert ds.scenario.seed == 3 and ds.scenario.duration_s == 10.0
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]  # no temporary left behind
    # Same scenario + seed -> identical file contents.
    out2 = tmp_path / "e.npz"
    assert main(["simulate", "quick", "--duration", "10", "--seed", "3", "-o", str(out2)]) == 0
    with np.load(out, allow_pickle=False) as a, np.load(out2, allow_pickle=False) as b:
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])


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

    doc = (Path(__file__).resolve().parents[1] / "docs" / "dataset.md").read_text()
    for name, (shape, _) in {**MEASUREMENT_ARRAYS, **TRUTH_ARRAYS}.items():
        assert f"`{name}` | ({shape})" in doc, name
    for name in SPEC_FIELDS:
        assert f"`spec_{name}`" in doc, name


def test_readme_lists_every_scenario_key():
    import dataclasses
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    rows = {line.split("|")[1].strip().strip("`"): line for line in readme.splitlines()
            if line.startswith("| `")}
    s = scenario_from_dict({})
    for f in dataclasses.fields(s):
        sec = getattr(s, f.name)
        if dataclasses.is_dataclass(sec):
            assert f.name in rows, f"README's scenario-key table has no `{f.name}` row"
            for g in dataclasses.fields(sec):
                assert f"`{g.name}`" in rows[f.name], f"{f.name}.{g.name} missing in README"
