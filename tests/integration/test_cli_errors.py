"""The CLI on configuration errors (exit status 2, the key named, no traceback); fgnav simulate."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from fgnav.cli import main
from fgnav.measurements import load_dataset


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
