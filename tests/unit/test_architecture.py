"""The package's layers, checked by import-linter (contracts in pyproject.toml)."""

import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("lint-imports")
    if exe is None:
        pytest.fail("lint-imports (import-linter) is not installed: pip install -e '.[test]'")
    return subprocess.run([exe, "--no-cache"], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_import_contracts_hold():
    res = _lint(ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "broken" not in res.stdout.lower().replace("0 broken", "")


def test_a_cycle_breaks_the_contracts(tmp_path):
    """A deliberately added upward import (the EKF importing the CLI) is caught."""
    copy = tmp_path / "repo"
    shutil.copytree(ROOT / "fgnav", copy / "fgnav",
                    ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    shutil.copy(ROOT / "pyproject.toml", copy / "pyproject.toml")
    bad = copy / "fgnav" / "ekf" / "_cycle.py"
    bad.write_text(textwrap.dedent("""\
        from fgnav.cli import main  # an upward import: ekf -> cli -> ... -> ekf
        """))
    env_path = str(copy)
    res = subprocess.run([shutil.which("lint-imports"), "--no-cache"], cwd=copy,
                         capture_output=True, text=True, timeout=300,
                         env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"
                              + ":" + str(Path(sys.executable).parent)})
    assert res.returncode != 0, res.stdout
    assert "fgnav.ekf" in res.stdout and "fgnav.cli" in res.stdout


def test_every_module_has_a_layer():
    """A new top-level module must be placed in the layer contract (and so in the one-way
    order); otherwise import-linter would not look at it."""
    import pkgutil
    import tomllib

    import fgnav

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    layers = next(c for c in cfg["contracts"] if c["type"] == "layers")["layers"]
    placed = {m.strip().strip("()").removeprefix("fgnav.") for layer in layers
              for m in layer.split("|")}
    modules = {m.name for m in pkgutil.iter_modules(fgnav.__path__)}
    assert modules <= placed, sorted(modules - placed)
    forbidden = next(c for c in cfg["contracts"] if c.get("forbidden_modules") == ["gtsam"])
    sources = {m.removeprefix("fgnav.") for m in forbidden["source_modules"]}
    assert sources == modules - {"graph"}, sorted((modules - {"graph"}) ^ sources)
