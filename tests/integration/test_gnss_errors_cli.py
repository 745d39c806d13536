"""The correlated GNSS error model and the graph error states through the command line."""

import numpy as np
import pytest

from fgnav.cli import main
from fgnav.measurements import load_dataset


def test_simulate_realistic_writes_the_errors_and_their_size(tmp_path):
    out = tmp_path / "r.npz"
    assert main(["simulate", "quick", "--duration", "10", "--set", "swarm.wingmen=1",
                 "--set", "uwb.nlos_links=0",
                 "--set", "gnss.error_model=realistic", "-o", str(out)]) == 0
    ds = load_dataset(out)
    assert ds.scenario.gnss.error_model == "realistic"
    e = ds.truth.gnss_pr_error_m
    assert np.array_equal(np.isfinite(e), np.isfinite(ds.gnss_pr_m))
    assert 1.0 < ds.spec.gnss_pr_sd_m < 10.0  # the model's total, not the white 3 m key


@pytest.mark.parametrize("setting, key", [
    ("gnss.error_model=coloured", "gnss.error_model"),
    ("gnss.iono_tau_s=0", "gnss.iono_tau_s"),
    ("gnss.receiver_noise_sd_m=-0.1", "gnss.receiver_noise_sd_m"),
    ("graph.gnss_error_tau_s=0", "graph.gnss_error_tau_s"),
    ("graph.gnss_white_sd_m=0", "graph.gnss_white_sd_m"),
    ("graph.gnss_error_states=yes", "graph.gnss_error_states"),
])
def test_bad_error_keys_are_refused_in_one_line(tmp_path, capsys, setting, key):
    rc = main(["run", "quick", "--set", setting, "--pipelines", "tc:none", "--out",
               str(tmp_path / "o"), "-q", "--no-figures"])
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in err
