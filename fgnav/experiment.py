"""``fgnav run``: simulate (or load) a dataset, run the pipelines, print and write the report."""

from __future__ import annotations

import sys

from fgnav.cli import _load, _stderr_progress, describe_dataset


def main_run(args) -> int:
    from fgnav.dataset import load_dataset
    from fgnav.sim import simulate

    say = _stderr_progress(not args.quiet and sys.stderr.isatty())
    if args.dataset is not None:
        ds = load_dataset(args.dataset)
    else:
        ds = simulate(_load(args), progress=say)
    print(describe_dataset(ds))
    return 0
