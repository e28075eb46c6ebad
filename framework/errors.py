"""One exception type per layer.

Each error gathers every problem it found and says where (file:line and field
path, a key expression, a plugin name) and, where it can, what to do. The CLI
prints them on stderr without a traceback (they are the user's mistakes, not
ours) and exits with the error's :class:`ExitCode`, the one table of exit
statuses every command uses.
"""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """The exit status of every ``irmap`` command (docs/cli.md): scripts may rely on these."""

    #: done as asked
    OK = 0
    #: a failure while running: a node of the session failed, a file could not be written
    FAILURE = 1
    #: bad input or usage: an unknown option, a file that is missing or invalid, no such session,
    #: a node or learner that nothing answers for; nothing was done
    USAGE = 2
    #: data lost: the session lost scans; or the answer to a swap's commit never came, so whether the
    #: node switched is not known
    LOST = 3
    #: refused by a peer: a learner refused the swap, the grid the map request, a session's router
    #: the credentials
    REFUSED = 4
    #: stopped by Ctrl-C (SIGINT) before it was done: 128 + 2, as a shell reports it
    INTERRUPTED = 130


class IrmapError(Exception):
    """Base of all irmap errors: a headline plus a list of problems.

    ``exit_code`` is what the CLI exits with when it stops on this error: the class's (bad
    input, by default: these errors are the user's mistakes), or the one given for this error.
    """

    exit_code: ExitCode = ExitCode.USAGE

    def __init__(self, headline: str, problems: list[str] | None = None, *, exit_code: ExitCode | None = None):
        self.headline = headline
        self.problems = list(problems or [])
        if exit_code is not None:
            self.exit_code = ExitCode(exit_code)
        super().__init__(str(self))

    def __str__(self) -> str:
        if not self.problems:
            return self.headline
        return self.headline + "\n" + "\n".join(f"  {p}" for p in self.problems)


class ManifestError(IrmapError):
    """A manifest, world file or ``--set`` override is invalid."""


class PluginError(IrmapError):
    """A node kind cannot be found or does not fit the node contract."""


class DecodeError(IrmapError):
    """A payload on the bus is not a valid irmap message."""


class BusError(IrmapError):
    """The bus cannot be opened or configured."""


class LaunchError(IrmapError):
    """A session cannot be started or one of its nodes failed."""


class ModelError(IrmapError):
    """An ONNX model does not fit the learner contract (``learners_onnx/contract.py``)."""
