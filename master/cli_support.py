"""What the results commands share (viz_cli, walk_cli, archive_cli): the guard of their expected errors,
the run they read, the arguments that name it, and a progress line on stderr.

Expected failures (no such run, deme or generation; a foreign or damaged file; a format that
cannot be written; a bad archive) print one line on stderr and exit with 2. Heavy modules are
imported inside the handlers, so that registering the commands costs nothing.
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Final, TextIO

if TYPE_CHECKING:
    from demewalk.master.store import RunRecord, Store

Handler = Callable[[argparse.Namespace], int]

#: The expected errors, as (module, class). Each is caught once its module is loaded: an error of a
#: module never imported cannot have been raised, and the guard must not import the renderer (a
#: second of PyBullet) to find that out.
_EXPECTED: Final = (
    ("demewalk.master.archive", "ArchiveError"),
    ("demewalk.common.config", "ConfigError"),
    ("demewalk.worker.render", "RenderError"),
    ("demewalk.master.store", "StoreError"),
    ("demewalk.master.export", "VizError"),
)


def _expected_errors() -> tuple[type[BaseException], ...]:
    return tuple(getattr(sys.modules[module], name) for module, name in _EXPECTED if module in sys.modules)


def guarded(handler: Handler) -> Handler:
    """The handler with its expected errors turned into one line on stderr and exit code 2."""
    @functools.wraps(handler)
    def run(args: argparse.Namespace) -> int:
        try:
            return handler(args)
        except Exception as err:
            if not isinstance(err, _expected_errors()):
                raise
            print(f"demewalk {args.command}: {err}", file=sys.stderr)
            return 2
    return run


def open_run(args: argparse.Namespace) -> tuple[Store, RunRecord]:
    """The store named by args.db and its run args.run (default: the file's first); close the store."""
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
    p.add_argument("--run", metavar="NAME", help="run name inside the file (default: its first run)")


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
