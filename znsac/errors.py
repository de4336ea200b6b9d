"""The project's own error types: one line that names the file or parameter and what is wrong."""


class ZnsacError(Exception):
    """Base class. The command line prints ``str(err)`` on one line and exits with status 2."""


class DataError(ZnsacError, ValueError):
    """A dataset file or dataset name is unusable (message names the file and the problem)."""


class ConfigError(ZnsacError, ValueError):
    """A parameter is invalid (message names the parameter, its value and what is allowed)."""


class RunError(ZnsacError):
    """A run cannot go on: a refused overwrite, a non-finite loss, a failed write."""


class OtherDrawError(DataError):
    """A dataset made here has a manifest entry's recipe but other arrays: this machine does not reproduce
    the committed dataset (``znsac.generate.other_draw``), and nothing was written."""
