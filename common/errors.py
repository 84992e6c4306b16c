"""The base of every expected failure of a `demewalk` command.

An expected failure is one the user can mend: bad input (an unknown config key, a genome of the
wrong size), a file that is not what the command needs (foreign, damaged, of a newer schema), or a
request the data cannot meet (no such run, deme or generation). Its message is the one line the
user is shown, and its class carries the exit code of the process. Anything else is a bug and keeps
its traceback.

It lives on the ground floor because the errors of common/ (ConfigError, GenomeError) derive from
it as much as those of master/; the guard that turns one into a line and an exit code is
master/cli_support.py run_command.
"""

from __future__ import annotations

from typing import ClassVar

#: The exit code of bad input: what argparse gives a bad argument, and what every CliError gives.
BAD_INPUT = 2


class CliError(Exception):
    """A failure the user can mend; str(err) is the one line that says what is wrong, and often what
    to do, and exit_code is the process's exit code."""

    exit_code: ClassVar[int] = BAD_INPUT
