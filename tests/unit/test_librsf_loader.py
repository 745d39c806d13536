"""libRSF text loaders: the shipped files load, malformed lines give one DataError naming file
and line."""

from pathlib import Path

import numpy as np
import pytest

from fgnav.errors import DataError
from fgnav.measurements.librsf import is_librsf_text, load_librsf, load_librsf_truth

DATA = Path(__file__).resolve().parents[1] / "data" / "librsf"
BERLIN = DATA / "smartloc_berlin_potsdamer_platz"
LAB = DATA / "indoor_uwb_labyrinth"

PR = ("pseudorange3 0 19949087.65 25 14567933.9 2809850.9 21875628.0 12 1 85.1 49\n"
      "pseudorange3 0 19713469.01 64 18145814.9 11532054.1 13684003.6 320 4 58.1 40\n")
ODO = "odom3 0 5.85 0 0 0 0 -0.0059 0.0025 0.0009 0.0009 4e-06 4e-06 4e-06\n"


def test_shipped_files_load_with_the_measured_counts():
    a = load_librsf(BERLIN / "Berlin_Potsdamer_Platz_Input.txt")
    assert a.kind == "gnss"
    assert a.pseudoranges.pr_m.size == 20038  # data README: 20038 pseudoranges
    assert a.pseudoranges.epochs()[0].size == 1372  # 1372 epochs
    assert set(np.unique(a.pseudoranges.system)) == {1, 4}
    assert a.odometry3.t_s.size == 1372
    t = load_librsf_truth(BERLIN / "Berlin_Potsdamer_Platz_GT.txt")
    assert t.dim == 3 and t.t_s.size == 1372
    b = load_librsf(LAB / "Indoor_UWB_Input.txt")
    assert b.kind == "uwb2d" and b.ranges2.range_m.size == 233
    assert sorted(np.unique(b.ranges2.anchor_id)) == [105, 107, 108, 109]
    np.testing.assert_allclose(b.odometry2.wheel_base_m, 0.0785)
    assert load_librsf_truth(LAB / "Indoor_UWB_GT.txt").dim == 2
    assert is_librsf_text(LAB / "Indoor_UWB_Input.txt")


def test_fields_parse_units(tmp_path):
    f = tmp_path / "in.txt"
    f.write_text(PR + ODO)
    a = load_librsf(f)
    assert a.pseudoranges.elevation_rad[0] == pytest.approx(np.deg2rad(85.1))
    assert a.pseudoranges.var_m2.tolist() == [25.0, 64.0]
    np.testing.assert_allclose(a.odometry3.rate_b_radps[0], [0, 0, -0.0059])


@pytest.mark.parametrize("bad, where", [
    ("pseudorange3 0 1e7 25 1 2 3 12 1 85.1\n", ":3: pseudorange3 needs 11 columns, got 10"),
    ("pseudorange3 0 1e7 25 1 2 x 12 1 85.1 40\n", ":3: pseudorange3: non-numeric value 'x'"),
    ("pseudorange3 0 nan 25 1 2 3 12 1 85.1 40\n", ":3: pseudorange3: non-finite"),
    ("pseudorange3 -1 1e7 25 1 2 3 12 1 85.1 40\n", ":3: pseudorange3: time -1.0 s does not"),
    ("pseudorange3 0 1e7 0 1 2 3 12 1 85.1 40\n", ":3: pseudorange3: variance must be > 0"),
    ("pseudorange3 0 1e7 25 1 2 3 12 3 85.1 40\n", ":3: pseudorange3: system must be"),
    ("banana 0 1\n", ":3: unknown line type 'banana'"),
    ("point3 0 1 2 3 0 0 0 0 0 0 0 0 0\n", ":3: a 'point3' line does not belong"),
])
def test_malformed_lines_name_file_and_line(tmp_path, bad, where):
    f = tmp_path / "in.txt"
    f.write_text(PR + bad + ODO)
    with pytest.raises(DataError) as ei:
        load_librsf(f)
    msg = str(ei.value)
    assert msg.startswith(str(f)) and where in msg, msg


def test_odometry_time_must_increase(tmp_path):
    f = tmp_path / "in.txt"
    f.write_text(PR + ODO + ODO)
    with pytest.raises(DataError, match=r"in.txt:4: odom3: time 0.0 s does not follow"):
        load_librsf(f)


def test_truth_file_refuses_sensor_lines_and_mixed_dims(tmp_path):
    f = tmp_path / "gt.txt"
    f.write_text(ODO)
    with pytest.raises(DataError, match="does not belong"):
        load_librsf_truth(f)
    f.write_text("point3 0 1 2 3 0 0 0 0 0 0 0 0 0\npoint2 0 1 2 0 0 0 0\n")
    with pytest.raises(DataError, match="both point3 and point2"):
        load_librsf_truth(f)


def test_empty_and_unreadable(tmp_path):
    f = tmp_path / "e.txt"
    f.write_text("\n\n")
    with pytest.raises(DataError, match="no libRSF measurement lines"):
        load_librsf(f)
    with pytest.raises(DataError, match="cannot read"):
        load_librsf(tmp_path / "missing.txt")
    f.write_text(ODO)
    with pytest.raises(DataError, match="no ranging measurements"):
        load_librsf(f)
