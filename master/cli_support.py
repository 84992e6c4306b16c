"""What every `demewalk` command shares: the one guard of its expected errors, the run it reads, the
arguments that name it, and a progress line on stderr.

The guard (run_command) is the command line's contract for failures. An expected failure is a
CliError (demewalk/common/errors.py: ConfigError, GenomeError, StoreError, ArchiveError,
VizError, DashboardError derive from it) or one of the few errors raised below the command line
that do not derive from it (_OTHERS); either becomes one line on stderr, "demewalk COMMAND: what
is wrong", and its exit code (2). Anything else is a bug and keeps its traceback. Ctrl-C and the
stop signals are main's (master/cli.py), around this guard.

The run: every command that reads a database names its run with --run NAME, or leaves it out for
the file's only run; a file of several runs is refused with their names (export.pick_run), so that
no command shows a run the user did not mean. Heavy modules are imported inside the handlers, so
that registering the commands costs nothing.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Final, TextIO

from demewalk.common.errors import BAD_INPUT, CliError

if TYPE_CHECKING:
    from demewalk.master.store import RunRecord, Store

#: The expected errors that are not CliErrors, as (module, class, what the line adds), most derived
#: first. Each is caught once its module is loaded: an error of a module never imported cannot have
#: been raised, and the guard must not import the renderer (a second of PyBullet) or the dispatcher
#: to find that out. They are raised where the command line is not the only caller (a worker's
#: render, a dispatcher's job book), which is why they do not derive from CliError.
_OTHERS: Final = (
    ("builtins", "FileNotFoundError", ""),
    ("demewalk.worker.picture", "RenderError", ""),
    ("demewalk.master.dispatch.book", "SpotCheckMismatch",
     "; the run stopped (--on-mismatch stop), its committed results are kept (find the worker that computes "
     "other numbers, take it out, and run the same command to resume)"),
    ("demewalk.master.dispatch.book", "JobFailedError",
     "; the run stopped, its committed results are kept (fix the cause and run the same command to resume)"),
)


def _advice(err: BaseException) -> str | None:
    """What the line of an expected error that is not a CliError adds to its message; None for a bug."""
    for module, name, advice in _OTHERS:
        found = sys.modules.get(module)
        if found is not None and isinstance(err, getattr(found, name)):
            return advice
    return None


def run_command(args: argparse.Namespace) -> int:
    """Run args' command (args.func); its exit code. An expected failure is one line on stderr that
    names the command, and the error's exit code; any other error propagates."""
    try:
        return int(args.func(args))
    except CliError as err:
        print(f"demewalk {args.command}: {err}", file=sys.stderr)
        return err.exit_code
    except Exception as err:
        advice = _advice(err)
        if advice is None:
            raise
        print(f"demewalk {args.command}: {err}{advice}", file=sys.stderr)
        return BAD_INPUT


def open_run(args: argparse.Namespace) -> tuple[Store, RunRecord]:
    """The store named by args.db and its run: args.run, or the file's only run (export.pick_run);
    the caller closes the store."""
    from demewalk.master.export import open_store, pick_run

    store = open_store(args.db)
    try:
        return store, pick_run(store, args.run)
    except BaseException:
        store.close()
        raise


def add_run_args(p: argparse.ArgumentParser) -> None:
    """The run's database and --run NAME."""
    p.add_argument("db", metavar="DB", help="the run's SQLite database")
    p.add_argument("--run", metavar="NAME", help="run name inside the file (default: its only run)")


def add_deme_generation_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    """--deme K (whose best) and --generation G (its best then)."""
    if required:
        p.add_argument("--deme", type=int, required=True, metavar="K", help="the deme whose best individual to use")
    else:
        p.add_argument("--deme", type=int, metavar="K",
                       help="the deme whose best to use; with --controller, the deme test to do (default: "
                            "the whole task)")
    p.add_argument("--generation", type=int, metavar="G",
                   help="its best at generation G (default: the latest generation with a stored best)")


class StderrProgress:
    """Prints "what: frames done/total" on stderr: in place on a terminal, else every tenth."""

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out or sys.stderr
        self._last: dict[str, int] = {}

    def __call__(self, what: str, done: int, total: int) -> None:
        tty = self.out.isatty()
        step = max(1, total // 10)
        if tty:
            end = "\n" if done == total else ""
            print(f"\r{what}: frames {done}/{total}", end=end, file=self.out, flush=True)
        elif done == total or done // step != self._last.get(what, -1):
            self._last[what] = done // step
            print(f"{what}: frames {done}/{total}", file=self.out, flush=True)
