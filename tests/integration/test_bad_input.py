"""The bad-input catalogue: configs, datasets, sensor faults and output locations, each through
the command line as a user would meet it.

Every refused case asserts exit status 2, one ``fgnav: error:`` line naming the problem, no
traceback, and no file left under a final name; every fault case asserts that the run finishes
and its report flags the fault.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fgnav.cli import main
from fgnav.measurements import load_dataset, save_dataset
from fgnav.scenario import load_scenario
from fgnav.sim import simulate

FAST = "tc:none,ekf:none,ekf:detect"


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A 70 s quick dataset (v2 file) and its arrays."""
    ds = simulate(load_scenario("quick", duration_s=70.0, seed=3))
    path = save_dataset(ds, tmp_path_factory.mktemp("ds") / "small.npz")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return path, arrays


def _write(tmp_path: Path, arrays: dict, name="bad.npz") -> Path:
    p = tmp_path / name
    np.savez(p, **arrays)
    return p


def _refused(capsys, argv, *needles):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("fgnav: error:"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


# ---- configs --------------------------------------------------------------------------------

@pytest.mark.parametrize("sets, key", [
    (["graph.keyframe_hz=0.3"], "graph.keyframe_hz"),
    (["graph.keyframe_hz=0.5"], "graph.keyframe_hz"),
    (["graph.keyframe_hz=3"], "graph.keyframe_hz"),
    (["gnss.rate_hz=2"], "gnss.rate_hz"),
    (["uwb.rate_hz=0.5"], "uwb.rate_hz"),
    (["swarm.wingmen=3", "uwb.nlos_links=2"], "nlos.rwgh_min_subset"),
    (["nlos.rwgh_min_subset=10"], "nlos.rwgh_min_subset"),
    (["swarm.wingmen=20", "swarm.min_volume_ratio=0"], "rwgh"),
    (["ekf.wingman_error_tau_s=-1"], "ekf.wingman_error_tau_s"),
    (["ekf.bogus=1"], "ekf.bogus"),
    (["graph.factorization=LU"], "graph.factorization"),
], ids=lambda v: v if isinstance(v, str) else ",".join(v))
def test_cross_field_rules_refused_before_any_work(tmp_path, capsys, sets, key):
    args = ["run", "quick", "--duration", "70", "--out", str(tmp_path / "o"), "-q"]
    for s in sets:
        args += ["--set", s]
    if key in ("rwgh", "nlos.rwgh_min_subset"):
        args += ["--pipelines", "ekf:rwgh"]
    t0 = time.perf_counter()
    _refused(capsys, args, key)
    assert time.perf_counter() - t0 < 10.0  # refused before simulating
    assert not (tmp_path / "o").exists()


def test_binary_scenario_file(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_bytes(bytes(range(256)) * 4)
    _refused(capsys, ["run", str(p)], "not a text file")


def test_seed_and_duration_refused_with_a_dataset(small, capsys):
    _refused(capsys, ["run", "--dataset", str(small[0]), "--seed", "3"], "--seed")
    _refused(capsys, ["run", "--dataset", str(small[0]), "--duration", "9"], "--duration")


def test_simulator_keys_refused_with_a_dataset(small, capsys):
    _refused(capsys, ["run", "--dataset", str(small[0]), "--set", "uwb.sigma_m=1"],
             "uwb.sigma_m")


def test_impossible_memory_refused_with_the_estimate(tmp_path, capsys):
    line = _refused(capsys, ["simulate", "quick", "--duration", "190000", "--set",
                             "swarm.wingmen=30", "--set", "swarm.min_volume_ratio=0", "--set",
                             "uwb.nlos_links=2", "-o", str(tmp_path / "x.npz")], "GiB")
    assert "duration_s" in line and not list(tmp_path.iterdir())


def test_bench_checks_its_duration(capsys):
    _refused(capsys, ["bench", "--duration", "60"], "warm-up")


# ---- dataset files --------------------------------------------------------------------------

def _corrupt_files(tmp_path: Path, good: Path) -> dict[str, Path]:
    raw = good.read_bytes()
    cases = {
        "empty": b"",
        "truncated": raw[: len(raw) // 3],
        "text": b"just some text\n" * 10,
        "random": bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8)),
    }
    out = {}
    for name, data in cases.items():
        p = tmp_path / f"{name}.npz"
        p.write_bytes(data)
        out[name] = p
    return out


@pytest.mark.parametrize("case", ["empty", "truncated", "text", "random"])
def test_corrupt_dataset_files(tmp_path, small, capsys, case):
    p = _corrupt_files(tmp_path, small[0])[case]
    line = _refused(capsys, ["run", "--dataset", str(p), "--out", str(tmp_path / "o")],
                    str(p))
    assert "allow_pickle" not in line


def _mutations(arrays: dict) -> dict:
    """name -> (mutated arrays, text the error must contain)."""
    a = arrays

    def with_(**kw):
        d = dict(a)
        d.update(kw)
        return d

    gyro_nan = a["imu_gyro_radps"].copy()
    gyro_nan[2, 500, 0] = np.nan
    gyro_inf = a["imu_accel_mps2"].copy()
    gyro_inf[0, 7, 1] = np.inf
    init_nan = a["init_lla"].copy()
    init_nan[0, 0] = np.nan
    t_shift = a["t_gnss_s"] + 0.004
    t_back = a["t_uwb_s"].copy()
    t_back[10] = t_back[9] - 0.1
    t_imu_back = a["t_imu_s"].copy()
    t_imu_back[100] = t_imu_back[99]
    uwb_neg = a["uwb_range_m"].copy()
    uwb_neg[1, 3] = -2.0
    uwb_zero = a["uwb_range_m"].copy()
    uwb_zero[4, 30] = 0.0
    quat = a["init_quat_nb"] * 2.0
    return {
        "string array": (with_(uwb_range_m=a["uwb_range_m"].astype(str)), "uwb_range_m"),
        "float32 array": (with_(gnss_pr_m=a["gnss_pr_m"].astype(np.float32)), "gnss_pr_m"),
        "int array": (with_(init_clock_bias_s=np.zeros(a["init_clock_bias_s"].shape, int)),
                      "init_clock_bias_s"),
        "float32 times": (with_(t_imu_s=a["t_imu_s"].astype(np.float32)), "t_imu_s"),
        "NaN IMU": (with_(imu_gyro_radps=gyro_nan), "imu_gyro_radps"),
        "inf IMU": (with_(imu_accel_mps2=gyro_inf), "imu_accel_mps2"),
        "NaN initial position": (with_(init_lla=init_nan), "init_lla"),
        "shifted GNSS times": (with_(t_gnss_s=t_shift), "t_gnss_s"),
        "non-monotonic UWB times": (with_(t_uwb_s=t_back), "t_uwb_s"),
        "repeated IMU time": (with_(t_imu_s=t_imu_back), "t_imu_s"),
        "negative range": (with_(uwb_range_m=uwb_neg), "uwb_range_m"),
        "zero range": (with_(uwb_range_m=uwb_zero), "uwb_range_m"),
        "wrong shape": (with_(uwb_range_m=a["uwb_range_m"][:, :-1]), "uwb_range_m"),
        "missing array": ({k: v for k, v in a.items() if k != "gnss_prr_mps"}, "gnss_prr_mps"),
        "non-unit quaternion": (with_(init_quat_nb=quat), "init_quat_nb"),
        "negative sigma": (with_(spec_uwb_range_sd_m=np.array(-1.0)), "spec_uwb_range_sd_m"),
        "unknown array": (with_(extra=np.zeros(3)), "extra"),
        "malformed scenario_toml": (with_(scenario_toml=np.array("this = is = not toml")),
                                    "scenario_toml"),
        "bytes scenario_toml": (with_(scenario_toml=np.array(b"name = 'x'")), "scenario_toml"),
        "partial truth": ({k: v for k, v in a.items() if k != "truth_range_m"},
                          "truth_range_m"),
        "bad format_version": (with_(format_version=np.array(7)), "format_version"),
    }


@pytest.mark.parametrize("case", [
    "string array", "float32 array", "int array", "float32 times", "NaN IMU", "inf IMU",
    "NaN initial position", "shifted GNSS times", "non-monotonic UWB times",
    "repeated IMU time", "negative range", "zero range", "wrong shape", "missing array",
    "non-unit quaternion", "negative sigma", "unknown array", "malformed scenario_toml",
    "bytes scenario_toml", "partial truth", "bad format_version"])
def test_dataset_contents_checked_at_load(tmp_path, small, capsys, case):
    arrays, needle = _mutations(small[1])[case]
    p = _write(tmp_path, arrays)
    _refused(capsys, ["run", "--dataset", str(p), "--pipelines", "tc:none", "--out",
                      str(tmp_path / "o")], needle)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("change, needle", [
    ({"swarm": {"wingmen": 4}, "uwb": {"nlos_links": [2, 3]}}, "swarm.wingmen"),
    ({"gnss": {"host_visible": 1}}, "gnss.host_visible"),
    ({"imu": {"rate_hz": 50.0}}, "imu.rate_hz"),
    ({"duration_s": 500.0}, "duration_s"),
])
def test_embedded_scenario_must_match_the_arrays(tmp_path, small, capsys, change, needle):
    import tomllib

    import tomli_w

    arrays = dict(small[1])
    scn = tomllib.loads(str(arrays["scenario_toml"]))
    for k, v in change.items():
        if isinstance(v, dict):
            scn[k].update(v)
        else:
            scn[k] = v
    arrays["scenario_toml"] = np.array(tomli_w.dumps(scn))
    p = _write(tmp_path, arrays)
    _refused(capsys, ["run", "--dataset", str(p), "--pipelines", "tc:none"], needle)


def test_old_version_files_still_load(small, tmp_path):
    """A version-1 file (unit-less names, no spec arrays) converts on load to the same data."""
    from fgnav.measurements.npzfile import V1_NAMES

    inverse = {v: k for k, v in V1_NAMES.items()}
    v1 = {inverse[k]: v for k, v in small[1].items() if k in inverse}
    v1["scenario_toml"] = small[1]["scenario_toml"]
    p = _write(tmp_path, v1, "v1.npz")
    a, b = load_dataset(p), load_dataset(small[0])
    assert a.spec == b.spec
    for k, v in b.measurements().items():
        np.testing.assert_array_equal(getattr(a, k), v)
    np.testing.assert_array_equal(a.truth.uwb_nlos, b.truth.uwb_nlos)


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_random_corruptions_load_or_are_refused(small, data):
    """A random corruption of one array either loads (then it is a valid dataset) or is refused
    with a DataError naming the array -- never another exception."""
    from fgnav.errors import DataError

    arrays = dict(small[1])
    name = data.draw(st.sampled_from(sorted(k for k in arrays if k != "scenario_toml")))
    a = np.array(arrays[name], copy=True)
    kind = data.draw(st.sampled_from(["nan", "inf", "neg", "big", "dtype", "drop-last"]))
    if a.size and kind in ("nan", "inf", "neg", "big") and a.dtype.kind == "f":
        i = data.draw(st.integers(0, a.size - 1))
        a.flat[i] = {"nan": np.nan, "inf": np.inf, "neg": -abs(a.flat[i]) - 1.0,
                     "big": 1e30}[kind]
    elif kind == "dtype":
        a = a.astype(np.float32) if a.dtype.kind == "f" else a.astype(np.int64)
    elif kind == "drop-last" and a.ndim:
        a = a[..., :-1] if a.shape[-1] > 1 else a
    arrays[name] = a
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"fgnav-hyp-{os.getpid()}.npz"
    tmp.write_bytes(buf.getvalue())
    try:
        try:
            ds = load_dataset(tmp)
        except DataError as exc:
            assert str(exc)
        else:
            assert np.isfinite(ds.t_imu_s).all() and ds.n_uavs >= 1
    finally:
        tmp.unlink()


# ---- sensor faults: the run finishes, the report flags them ---------------------------------

def _fault_dataset(small, tmp_path, fault: str) -> Path:
    arrays = dict(small[1])
    if fault == "frozen host pseudoranges":
        pr = arrays["gnss_pr_m"].copy()
        pr[0, 20:] = pr[0, 20]
        arrays["gnss_pr_m"] = pr
    elif fault == "frozen UWB link":
        r = arrays["uwb_range_m"].copy()
        r[2, 200:] = r[2, 200]
        arrays["uwb_range_m"] = r
    elif fault == "permanent large NLOS on all links":
        rng = np.random.default_rng(0)
        arrays["uwb_range_m"] = arrays["uwb_range_m"] + rng.uniform(500, 1000,
                                                                    arrays["uwb_range_m"].shape)
    return _write(tmp_path, arrays)


@pytest.mark.parametrize("fault, needle", [
    ("frozen host pseudoranges", "pseudoranges frozen"),
    ("frozen UWB link", "range frozen"),
    ("permanent large NLOS on all links", "UWB ranges disagree"),
])
def test_stuck_or_impossible_sensors_are_flagged(small, tmp_path, capsys, fault, needle):
    p = _fault_dataset(small, tmp_path, fault)
    out = tmp_path / "o"
    rc = main(["run", "--dataset", str(p), "--pipelines", FAST, "--out", str(out), "-q",
               "--no-figures"])
    err = capsys.readouterr().err
    rep = json.loads((out / "report.json").read_text())
    assert rc in (0, 1) and "Traceback" not in err
    assert any(needle in w for w in rep["warnings"]), rep["warnings"]
    assert needle in (out / "report.md").read_text()
    assert "fgnav: warning:" in err


def test_a_failing_pipeline_becomes_a_row(small, tmp_path, capsys, monkeypatch):
    """One pipeline raising keeps every other result; the row says why; exit 1."""
    import dataclasses

    import fgnav.experiment
    from fgnav.pipelines import get

    def boom(ctx):
        raise RuntimeError("solver exploded")

    def get_with_a_broken_detect(name):
        spec = get(name)
        return dataclasses.replace(spec, run=boom) if name == "ekf:detect" else spec

    monkeypatch.setattr(fgnav.experiment, "get", get_with_a_broken_detect)
    out = tmp_path / "o"
    rc = main(["run", "--dataset", str(small[0]), "--pipelines", FAST, "--out", str(out),
               "-q", "--no-figures"])
    assert rc == 1
    rep = json.loads((out / "report.json").read_text())
    rows = {p["name"]: p for p in rep["pipelines"]}
    assert rows["ekf:detect"]["status"] == "failed"
    assert "solver exploded" in rows["ekf:detect"]["error"]
    assert rows["tc:none"]["status"] == "ok" and rows["ekf:none"]["status"] == "ok"
    assert "FAILED" in (out / "report.md").read_text()
    assert "ekf:detect" in capsys.readouterr().err


# ---- output locations ------------------------------------------------------------------------

def test_out_at_an_existing_file(small, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    _refused(capsys, ["run", "--dataset", str(small[0]), "--out", str(f)], "not a folder")


def test_out_under_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    _refused(capsys, ["simulate", "quick", "-o", str(f / "d.npz")], "not a folder")
    _refused(capsys, ["run", "quick", "--duration", "70", "--out", str(f / "sub")],
             "not a folder")
    _refused(capsys, ["sweep", "sweep_quick", "--workers", "1", "--out", str(f / "sw")],
             "not a folder")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_out_read_only(small, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o555)
    _refused(capsys, ["run", "--dataset", str(small[0]), "--out", str(ro / "x")], "cannot")


def test_out_read_only_as_root(small, tmp_path, capsys):
    """/proc is read-only even for root."""
    _refused(capsys, ["run", "--dataset", str(small[0]), "--out", "/proc/fgnav-out"],
             "/proc")


def test_file_targets_that_are_folders_or_devices(tmp_path, capsys):
    _refused(capsys, ["bench", "-o", str(tmp_path), "--duration", "100"], "is a folder")
    _refused(capsys, ["bench", "-o", "/dev/null", "--duration", "100"], "not a regular file")
    assert Path("/dev/null").is_char_device()


def test_a_reused_out_folder_loses_the_old_outputs_and_keeps_others(small, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "errors_xyz.png").write_bytes(b"stale figure")
    (out / "notes.txt").write_text("mine")
    assert main(["run", "--dataset", str(small[0]), "--pipelines", "tc:none", "--out",
                 str(out), "-q", "--no-figures"]) == 0
    assert not (out / "errors_xyz.png").exists()
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "report.json").is_file()


def test_two_runs_cannot_share_a_folder(small, tmp_path, capsys):
    from fgnav.outputs import RunFolder

    out = tmp_path / "o"
    with RunFolder(out, "--out", ()):
        _refused(capsys, ["run", "--dataset", str(small[0]), "--pipelines", "tc:none",
                          "--out", str(out), "-q", "--no-figures"], "in use")
    assert main(["run", "--dataset", str(small[0]), "--pipelines", "tc:none", "--out",
                 str(out), "-q", "--no-figures"]) == 0


def test_stale_temporaries_of_dead_writers_are_removed(tmp_path):
    from fgnav.atomic import write_text

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    from fgnav.atomic import _HOST

    stale = tmp_path / f".report.json.{_HOST}.{dead}.abc123.tmp"
    stale.write_text("half")
    elsewhere = tmp_path / f".report.json.otherhost.{dead}.abc123.tmp"  # e.g. a remote worker
    elsewhere.write_text("in flight")
    write_text(tmp_path / "report.json", "{}")
    assert not stale.exists()
    assert elsewhere.exists()


def test_sigterm_during_simulate_leaves_no_temporary(tmp_path):
    """SIGTERM while the dataset file is being written: the temporary file is removed."""
    out = tmp_path / "d.npz"
    proc = subprocess.Popen([sys.executable, "-m", "fgnav.cli", "simulate", "thesis_8sats",
                             "--duration", "400", "-o", str(out), "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    saw_tmp = False
    while time.time() < deadline and proc.poll() is None:
        if list(tmp_path.glob(".d.npz.*.tmp")):
            saw_tmp = True
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    assert saw_tmp, "the write finished before the test could interrupt it"
    assert proc.returncode == 128 + signal.SIGTERM
    assert not list(tmp_path.iterdir()), list(tmp_path.iterdir())
    assert b"Traceback" not in proc.stderr.read()


def test_two_sweeps_cannot_share_a_folder(tmp_path, capsys):
    from fgnav.outputs import RunFolder

    out = tmp_path / "sw"
    with RunFolder(out, "--out", ()):
        _refused(capsys, ["sweep", "sweep_quick", "--out", str(out), "--workers", "1", "-q"],
                 "in use")
    assert not (out / "records").exists()


def test_rwgh_epochs_without_enough_ranges_are_dropped_and_counted(small, tmp_path):
    """Epochs with fewer valid ranges than a 3D residual-weighted fix needs are dropped (never
    passed through raw) and counted in the report."""
    arrays = dict(small[1])
    r = arrays["uwb_range_m"].copy()
    r[3:, 100:200] = np.nan  # 3 of 9 links left for 100 epochs
    arrays["uwb_range_m"] = r
    p = _write(tmp_path, arrays)
    out = tmp_path / "o"
    assert main(["run", "--dataset", str(p), "--pipelines", "ekf:rwgh,ekf:irwgh", "--out",
                 str(out), "-q", "--no-figures"]) == 0
    rows = json.loads((out / "report.json").read_text())["pipelines"]
    for row in rows:
        assert row["rwgh_epochs_rejected"] >= 100, row["name"]


@pytest.mark.parametrize("argv, needle", [
    (["simulate", "quick", "-o", ""], "--output"),
    (["run", "quick", "--duration", "70", "--set", "ekf.cov_rate_hz=7"], "ekf.cov_rate_hz"),
    (["run", "quick", "--duration", "0"], "duration_s"),
    (["run", "quick", "--set", "duration_s=nan"], "duration_s"),
    (["run", "quick", "--set", "a.b.c=1"], "'a'"),
    (["run", "quick", "--set", "gnss=3"], "gnss"),
    (["run", "quick", "--set", "uwb.sigma_m=true"], "uwb.sigma_m"),
    (["run", "quick", "--pipelines", ","], "pipelines"),
])
def test_more_config_cases(capsys, argv, needle):
    _refused(capsys, argv, needle)


def test_a_folder_given_as_dataset(tmp_path, capsys):
    _refused(capsys, ["run", "--dataset", str(tmp_path)], "folder")


def test_a_full_disk_mid_run_fails_cleanly(small, tmp_path, capsys, monkeypatch):
    """The disk fills while the report is written: one line, exit 1, nothing half-written."""
    import errno

    import fgnav.atomic

    def no_space(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(fgnav.atomic.os, "fsync", no_space)
    out = tmp_path / "o"
    rc = main(["run", "--dataset", str(small[0]), "--pipelines", "tc:none", "--out", str(out),
               "-q", "--no-figures"])
    err = capsys.readouterr().err
    assert rc == 1 and "No space left on device" in err and "Traceback" not in err
    assert not out.exists()  # the folder this run created is removed again, nothing in it


def test_review_cases(small, tmp_path, capsys):
    """Cases a review found: a UWB rate below the GNSS rate, malformed spec fields, a clock that
    does not start at 0, the tc row's independence from the pipeline order, the exponent sweep
    without truth."""
    _refused(capsys, ["run", "quick", "--duration", "70", "--set", "uwb.rate_hz=0.5",
                      "--pipelines", "ekf:none"], "uwb.rate_hz")
    for name, value in (("spec_imu_rate_hz", np.array([100.0])),
                        ("spec_uwb_range_sd_m", np.zeros((2, 2)))):
        p = _write(tmp_path, {**small[1], name: value}, f"{name}.npz")
        _refused(capsys, ["run", "--dataset", str(p), "--pipelines", "tc:none"], name)
    shifted = dict(small[1])
    for k in ("t_imu_s", "t_gnss_s", "t_uwb_s"):
        shifted[k] = shifted[k] + 1000.0
    shifted.pop("scenario_toml")
    p = _write(tmp_path, shifted, "shifted.npz")
    reps = []
    for i, (path, names) in enumerate(((small[0], "tc:none"), (p, "tc:none"),
                                       (small[0], "ekf:none,tc:none"))):
        out = tmp_path / f"o{i}"
        assert main(["run", "--dataset", str(path), "--pipelines", names, "--out", str(out),
                     "-q", "--no-figures"]) == 0
        reps.append({r["name"]: r for r in json.loads((out / "report.json").read_text())
                     ["pipelines"]}["tc:none"])
    # same epochs scored, same numbers (to the float rounding of times shifted by 1000 s)
    assert reps[0]["host"]["n_epochs"] == reps[1]["host"]["n_epochs"]
    assert reps[1]["host"]["rmse_3d_m"] == pytest.approx(reps[0]["host"]["rmse_3d_m"], abs=1e-6)
    assert reps[0]["host"] == reps[2]["host"] and len(reps[2]["uavs"]) == 1
    assert "relative_rmse_m" not in reps[2]
    nt = save_dataset(load_dataset(small[0]).without_truth(), tmp_path / "nt.npz")
    _refused(capsys, ["run", "--dataset", str(nt), "--pipelines", "ekf:none",
                      "--exponent-sweep", "--out", str(tmp_path / "es")], "truth")
    assert not (tmp_path / "es").exists()


def test_the_run_folder_is_held_while_the_pipelines_compute(small, tmp_path, monkeypatch):
    """The lock is taken before the first pipeline runs, not only around the final writes: a
    second run that starts while the first computes is refused."""
    import fgnav.experiment
    from fgnav.errors import ConfigError
    from fgnav.outputs import RunFolder

    out = tmp_path / "o"
    seen = []
    real = fgnav.experiment.run_pipelines

    def run_pipelines_while_probing(ctx, names, **kw):
        with pytest.raises(ConfigError, match="in use"):
            with RunFolder(out, "--out", ()):
                pass
        seen.append(True)
        return real(ctx, names, **kw)

    monkeypatch.setattr(fgnav.experiment, "run_pipelines", run_pipelines_while_probing)
    assert main(["run", "--dataset", str(small[0]), "--pipelines", "tc:none", "--out",
                 str(out), "-q", "--no-figures"]) == 0
    assert seen == [True]


def test_a_default_set_leaves_out_what_cannot_run(tmp_path, capsys):
    """With 3 wingmen RWGH cannot run: named, it is refused; in the default set it is left out
    with a note, and the rest runs."""
    out = tmp_path / "o"
    assert main(["run", "quick", "--duration", "70", "--set", "swarm.wingmen=3", "--set",
                 "uwb.nlos_links=2", "--out", str(out), "-q", "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "ekf:irwgh left out of the default set" in err
    names = {r["name"] for r in json.loads((out / "report.json").read_text())["pipelines"]}
    assert "ekf:irwgh" not in names and "ekf:detect" in names
