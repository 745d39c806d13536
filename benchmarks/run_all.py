"""Every benchmark on the full thesis scenario: the same code as ``fgnav bench``.

Usage::

    python benchmarks/run_all.py [SCENARIO] [--duration S] [--pipelines a,b] [-o bench.json]

Simulates the scenario once (default ``thesis_8sats``, 3600 s), times the simulator's stages,
the shared wingmen filters, every EKF pipeline, classic vs improved RWGH per epoch and the graph
pipelines when they are registered, and writes ``bench.json`` (see :mod:`fgnav.bench`).
"""

from __future__ import annotations

import sys

from fgnav.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
