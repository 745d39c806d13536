"""Every fgnav error crosses a process boundary (a process pool, a Dask worker) intact.

The round trips run in a fresh interpreter that has not imported Dask: importing
``distributed`` changes how exceptions pickle, and a process pool's worker need not import it.
"""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys

import fgnav
from fgnav.errors import FgnavError

# (module, expression building one error of each class fgnav defines)
EXAMPLES = [
    ("fgnav.errors", "ConfigError('gnss.rate_hz', 'must be > 0')"),
    ("fgnav.errors", "DataError('dataset.npz: no UWB ranges')"),
    ("fgnav.errors", "SolverError('no solution')"),
    ("fgnav.config", "ScenarioError('uwb.nlos_links', 'expected an integer, got 2.5')"),
    ("fgnav.gnss.config", "GnssConfigError(\"gnss.systems: unknown system 'X'\")"),
    ("fgnav.graph.recovery", "GraphFailure('graph unsolvable at t = 12.0 s')"),
    ("fgnav.graph.loose", "LooseGraphError('QR failed')"),
    ("fgnav.gnss.rinex", "RinexError('obs.rnx: not a RINEX file')"),
    ("fgnav.apps.gnss", "GnssError('no epochs')"),
    # last: their modules import Dask
    ("fgnav.sweep.grid", "GridError('grid.toml', 'seeds', 'must be >= 1')"),
    ("fgnav.sweep.cluster", "SchedulerError('tcp://nowhere:8786: unreachable')"),
]

_ROUND_TRIP = """
import importlib, pickle, sys
mod = importlib.import_module({module!r})
err = eval({expr!r}, vars(mod))
dask = "distributed" in sys.modules
back = pickle.loads(pickle.dumps(err))
ok = (type(back) is type(err) and str(back) == str(err) and back.args == err.args
      and back.__dict__ == err.__dict__)
print(type(err).__name__, dask, ok)
"""


def _subclasses(cls):
    for sub in cls.__subclasses__():
        yield sub
        yield from _subclasses(sub)


def test_every_error_class_has_an_example():
    """A new error class anywhere in fgnav joins EXAMPLES (so its pickling is checked)."""
    for mod in pkgutil.walk_packages(fgnav.__path__, "fgnav."):
        importlib.import_module(mod.name)
    mine = {c.__name__ for c in _subclasses(FgnavError) if c.__module__.startswith("fgnav")}
    assert mine <= {expr.split("(")[0] for _, expr in EXAMPLES}


def test_errors_pickle_with_message_and_attributes():
    script = "\n".join(_ROUND_TRIP.format(module=m, expr=e) for m, e in EXAMPLES)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = [line.split() for line in out.stdout.splitlines()]
    assert len(rows) == len(EXAMPLES)
    for name, _dask, ok in rows:
        assert ok == "True", name
    # The check means something only where Dask is not imported: all rows but the last two.
    assert [dask for _, dask, _ in rows[:-2]] == ["False"] * (len(rows) - 2)
