"""The commands that move a run between machines: `demewalk archive` and `demewalk restore`.

`register(subparsers)` adds them to the `demewalk` parser. A bad archive, a foreign file or a name
already taken is an ArchiveError (a CliError): one line on stderr and exit code 2 (the guard of
master/cli_support.py); nothing is created.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from demewalk.common.argtypes import positive_int
from demewalk.master.archive import DEFAULT_KEEP_EVERY, ArchiveError, ArchiveSummary


def _show(verb: str, s: ArchiveSummary) -> None:
    print(f"{verb} run {s.run_name!r}: generation {s.generation}, {s.evaluations} evaluations, highest invaded "
          f"deme {s.highest_invaded}, config {s.config_digest[:12]}; {s.n_individuals} individuals, "
          f"{s.n_genomes} genomes, {s.n_evaluations} evaluations kept; {s.size_bytes / 1e6:.2f} MB")


def cmd_archive(args: argparse.Namespace) -> int:
    from demewalk.master.archive import write_archive
    from demewalk.master.export import open_store, pick_run

    with open_store(args.db) as store:
        run = pick_run(store, args.run)  # the run every command picks: a file of several needs --run
        summary = write_archive(store, run.name, Path(args.out), keep_every=args.keep_every)
    _show(f"{summary.path}:", summary)
    print(f"  continue it anywhere: demewalk run --db NEW.db --from-archive {summary.path} "
          f"--run {summary.run_name} --generations G")
    return 0


def cmd_restore(args: argparse.Namespace) -> int:
    from demewalk.master.archive import describe_archive, restore_archive

    if args.check:
        _show(f"{args.archive} holds", describe_archive(args.archive))
        return 0
    if not args.db:
        raise ArchiveError("restore needs --db NEW (or --check to only read the archive)")
    done = restore_archive(args.archive, Path(args.db), run_name=args.run)
    _show(f"restored into {done.db} (id {done.run_id}):", done.summary)
    print(f"  continue it: demewalk run --db {done.db} --run {done.run_name} --generations G")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add `archive` and `restore` to the demewalk parser."""
    p = sub.add_parser("archive", help="write a run to one compact, versioned file that another machine continues")
    p.add_argument("db", help="SQLite file of the run")
    p.add_argument("--run", metavar="NAME", help="run name inside the file (default: its only run)")
    p.add_argument("--out", required=True, metavar="FILE", help="archive to write (replaced atomically)")
    p.add_argument("--keep-every", type=positive_int, default=DEFAULT_KEEP_EVERY, metavar="N",
                   help=f"keep each deme's best genome every N generations (default {DEFAULT_KEEP_EVERY})")
    p.set_defaults(func=cmd_archive)
    p = sub.add_parser("restore", help="put an archived run into a SQLite file, ready to continue")
    p.add_argument("archive", help="archive written by `demewalk archive`")
    p.add_argument("--db", metavar="PATH", help="SQLite file to restore into (new, or without a run of that name)")
    p.add_argument("--run", metavar="NAME", help="name of the restored run (default: the archived name)")
    p.add_argument("--check", action="store_true", help="only check the archive and say what it holds")
    p.set_defaults(func=cmd_restore)
