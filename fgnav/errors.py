"""The error types of fgnav: one hierarchy, so the command line can turn each into one line.

* :class:`ConfigError`: a configuration key is unknown, has the wrong type or an impossible
  value (scenario files, ``--set`` overrides, grids, command options);
* :class:`DataError`: an input file or dataset is unreadable, incomplete or inconsistent;
* :class:`SolverError`: an estimator could not produce a solution from valid input.

The CLI prints ``fgnav: error: <message>`` for any :class:`FgnavError` and exits with status 2.
"""

from __future__ import annotations

__all__ = ["FgnavError", "ConfigError", "DataError", "SolverError"]


def _rebuild(cls: type, args: tuple, state: dict) -> FgnavError:
    """An error of class ``cls`` with ``args`` and attributes ``state``, without its __init__."""
    err = cls.__new__(cls, *args)
    err.args = args
    err.__dict__.update(state)
    return err


class FgnavError(Exception):
    """Base of every error fgnav raises on purpose (a message meant for the user).

    Every subclass pickles (to cross process boundaries: process pools, Dask workers) whatever
    its ``__init__`` takes: it is rebuilt from its ``args`` and attributes.
    """

    def __reduce__(self):
        return _rebuild, (type(self), self.args, dict(self.__dict__))


class ConfigError(FgnavError, ValueError):
    """A configuration key is unknown, has the wrong type or an impossible value.

    Parameters
    ----------
    key : str
        The dotted key (``gnss.rate_hz``) or the option name the problem belongs to.
    reason : str
        What is wrong, in one line.
    """

    def __init__(self, key: str, reason: str):
        self.key = key
        self.reason = reason
        super().__init__(f"'{key}': {reason}")


class DataError(FgnavError, ValueError):
    """An input file or dataset is unreadable, incomplete or inconsistent."""


class SolverError(FgnavError, RuntimeError):
    """An estimator failed on valid input (after its own recovery attempts)."""
