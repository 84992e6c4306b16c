"""The commands that show a run: plot, filmstrip, animate, replay, export, report, progress, verify, config-history.

`register(subparsers)` adds them to the `demewalk` parser; `python -m demewalk.master.viz_cli ...` runs them
alone. Each reads a run's SQLite database (`--run NAME` picks a run; without it, the file's only run, and
a file of several runs is refused with their names).
This module holds the commands that read the run's records (plot, export, report, progress,
verify, config-history, whose --supply is the one that writes: an old config the store lost;
`export --select` also tries the deme's bests again, master/selection.py); the ones that walk
a controller again (filmstrip, animate, replay) are walk_cli's. Expected
failures (no such run, deme or generation; a foreign file; a format that cannot be written) print
one line on stderr and exit with 2 (cli_support). Heavy modules are imported inside the handlers,
so that registering the commands costs nothing.
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from demewalk.common.argtypes import nonnegative_int, positive_int
from demewalk.master import walk_cli
from demewalk.master.cli_support import StderrProgress, add_deme_generation_args, add_run_args, open_run, run_command

if TYPE_CHECKING:
    from demewalk.master.export import Best
    from demewalk.master.selection import Outcome, SelectOptions
    from demewalk.master.store import RunRecord, Store

#: How many more held-out conditions the finalists of `export --select N --finalists K` meet, by default.
DEFAULT_FINAL_CONDITIONS = 100

# --------------------------------------------------------------------------------------------
# Handlers


def cmd_plot(args: argparse.Namespace) -> int:
    from demewalk.master.plots import check_figure_path, plot_run

    out = Path(args.out)
    check_figure_path(out)
    store, run = open_run(args)
    with store:
        plot_run(store, run, out, args.deme or None)
    print(f"wrote {out}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from demewalk.master import selection as sel
    from demewalk.master.export import VizError, export_controller, number_ranges, pick_best

    opts = _select_options(args)
    store, run = open_run(args)
    unknown: list[tuple[int, VizError]] = []  # (generation, why): bests evaluated under a config the store lost
    with store:
        extra = _archive_provenance(args.archive, run.name) if args.archive else {}
        bests = [pick_best(store, run, args.deme, args.generation)] if opts is None else sel.candidates(
            store, run, args.deme, opts.since_generation, opts.n_candidates,
            on_unknown_config=lambda g, err: unknown.append((g, err)))
    if unknown:
        print(f"demewalk export: skipped the bests of {len(unknown)} generation(s) "
              f"({number_ranges([g for g, _ in unknown])}): {unknown[-1][1]}", file=sys.stderr, flush=True)
    best = bests[0]
    if opts is not None:
        chosen = sel.select(bests, opts, on_round=functools.partial(_show_round, opts), on_outcome=_show_outcome)
        print("\n".join(sel.format_table(chosen)))
        best = chosen.chosen
        extra.update(chosen.provenance())
    out = export_controller(best, args.out, provenance=extra)
    print(f"wrote {out}: {best.label}, individual {best.individual.id} of run {run.name!r}")
    return 0


def _select_options(args: argparse.Namespace) -> SelectOptions | None:
    """export's --select and the options that go with it, checked; None without --select."""
    from demewalk.master import selection as sel
    from demewalk.master.export import VizError

    if args.select is None:
        given = [f for f, v in (("--select-seed", args.select_seed), ("--since-generation", args.since_generation),
                                ("--candidates", args.candidates), ("--processes", args.processes),
                                ("--finalists", args.finalists)) if v is not None]
        if given:
            raise VizError(f"{', '.join(given)} {'needs' if len(given) == 1 else 'need'} --select N")
    elif args.generation is not None:
        raise VizError("--select chooses among the deme's generations; it cannot be combined with --generation")
    if args.final_conditions is not None and args.finalists is None:
        raise VizError("--final-conditions needs --finalists K")
    if args.select is None:
        return None
    return sel.SelectOptions(
        n_conditions=args.select, seed=sel.DEFAULT_SEED if args.select_seed is None else args.select_seed,
        since_generation=args.since_generation,
        n_candidates=sel.DEFAULT_CANDIDATES if args.candidates is None else args.candidates,
        processes=args.processes or 1, n_finalists=args.finalists,
        n_final_conditions=DEFAULT_FINAL_CONDITIONS if args.final_conditions is None else args.final_conditions)


def _show_round(opts: SelectOptions, round_: int, bests: Sequence[Best]) -> None:
    """The line that opens a round of export --select: who is tried, on what."""
    from demewalk.common.deme_tests import ladder
    from demewalk.master.export import number_ranges

    if round_ == 1:
        deme = bests[-1].evaluation.deme
        test_s = ladder(bests[-1].config)[deme].end_s
        print(f"deme {deme}: {len(bests)} stored best(s), generations "
              f"{number_ranges([b.evaluation.generation for b in bests])}, each tried on the deme's {test_s:g} s "
              f"test under {opts.n_conditions} held-out conditions (seed {opts.seed})", flush=True)
    else:
        n, m = opts.n_conditions, opts.n_final_conditions
        print(f"finalists: the first round's {len(bests)} best, each tried again under {m} more held-out "
              f"conditions (numbers {n + 1} to {n + m} of seed {opts.seed})", flush=True)


def _show_outcome(o: Outcome) -> None:
    print(f"  generation {o.generation}: survived {o.n_survived} of {len(o.times_s)}, "
          f"mean time {o.mean_time_s:.2f} s", file=sys.stderr, flush=True)


def _archive_provenance(archive: str, run_name: str) -> dict[str, object]:
    """What a controller file's provenance says of the run's archive (demewalk archive)."""
    from demewalk.master.archive import describe_archive
    from demewalk.master.export import VizError

    # The archive the run was continued from: the file then says where its genome can be found again.
    info = describe_archive(archive)
    if info.run_name != run_name:
        raise VizError(f"{archive!r} holds run {info.run_name!r}, not {run_name!r}")
    return {"archive": Path(archive).name, "archive_sha256": info.sha256, "archive_generation": info.generation}


def cmd_report(args: argparse.Namespace) -> int:
    from demewalk.master.report import build_report

    out = Path(args.out)
    if len(args.db) > 1:
        return _report_side_by_side(args, out)
    args.db = args.db[0]
    store, run = open_run(args)
    with store:
        index, times = build_report(store, run, out, n_rows=args.rows, n_frames=args.frames,
                                    progress=StderrProgress())
    print(f"wrote {index} in {times.total_s:.1f} s (figure {times.figure_s:.1f} s, simulation "
          f"{times.record_s:.1f} s, filmstrip {times.filmstrip_s:.1f} s, animation {times.animation_s:.1f} s)")
    return 0


def _report_side_by_side(args: argparse.Namespace, out: Path) -> int:
    """`report A.db B.db ...`: the runs compared on one page, each run's own report beside it."""
    from contextlib import ExitStack

    from demewalk.master.compare import build_comparison
    from demewalk.master.export import open_store, pick_run
    from demewalk.master.report import build_report

    def one(store: Store, run: RunRecord, folder: Path) -> Path:
        print(f"report of run {run.name!r} ({store.path.name})", file=sys.stderr, flush=True)
        return build_report(store, run, folder, n_rows=args.rows, n_frames=args.frames,
                            progress=StderrProgress())[0]

    with ExitStack() as stack:
        stores = [stack.enter_context(open_store(db)) for db in args.db]
        runs = [pick_run(st, args.run) for st in stores]
        index = build_comparison(stores, runs, out, None if args.comparison_only else one)
    beside = "" if args.comparison_only else ", each run's own report in a folder beside it"
    print(f"wrote {index}: {len(runs)} runs side by side{beside}")
    return 0


def cmd_progress(args: argparse.Namespace) -> int:
    from demewalk.master.export import open_store, pick_run
    from demewalk.master.plots import check_figure_path
    from demewalk.master.progress import ProgressPoint, progress_figure, run_progress, write_csv

    out = Path(args.out) if args.out else None
    if out is not None:
        check_figure_path(out)
    series: list[tuple[str, list[ProgressPoint]]] = []
    for db in args.db:
        with open_store(db) as store:
            run = pick_run(store, args.run)
            label = run.name if len(args.db) == 1 else f"{Path(db).stem}:{run.name}"
            print(f"{label}: the stored best of each deme on the whole task, every {args.every} generation(s), "
                  f"{args.trials} held-out trials (seed {args.seed})")
            print(f"{'generation':>10} {'evaluations':>11} {'deme':>4} {'individual':>10} {'survived s':>10} "
                  f"{'of s':>5} {'score':>8}")

            def show(p: ProgressPoint) -> None:
                print(f"{p.generation:>10} {p.evaluations:>11} {p.deme:>4} {p.individual_id:>10} "
                      f"{p.time_survived_s:>10.2f} {p.task_length_s:>5.1f} {p.score:>8.2f}", flush=True)

            points = run_progress(store, run, every=args.every, n_trials=args.trials, seed=args.seed,
                                  on_point=show)
        series.append((label, points))
    if args.csv:
        print(f"wrote {write_csv(series, Path(args.csv))}")
    if out is not None:
        fig = progress_figure(series)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out)
        print(f"wrote {out}")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from demewalk.master.verify import Check, verify_run

    store, run = open_run(args)
    with store:
        print(f"run {run.name!r}: re-evaluating stored evaluations of every {args.every} generation(s)")

        def show(c: Check) -> None:
            stored = "failed" if c.stored_score is None else f"{c.stored_score:.6f}"
            print(f"  generation {c.generation:>6} deme {c.deme:>2} individual {c.individual_id:>8}: stored {stored} "
                  f"now {c.new_score:.6f} {'same' if c.same else 'DIFFERENT'}", flush=True)

        checks = verify_run(store, run, every=args.every, limit=args.limit, on_check=show)
    bad = [c for c in checks if not c.same]
    print(f"{len(checks) - len(bad)} of {len(checks)} evaluations reproduced bit for bit")
    return 1 if bad else 0


def cmd_config_history(args: argparse.Namespace) -> int:
    from demewalk.master import config_history as ch
    from demewalk.master.export import open_store, pick_run

    with open_store(args.db) as store:
        runs = [pick_run(store, args.run)] if args.run else list(store.runs())
        if args.supply:
            cfg, filled = ch.supply(store, args.supply, pick_run(store, args.run) if args.run else None)
            names = {r.id: r.name for r in runs}
            for c in filled:
                print(f"run {names[c.run_id]!r}, change at generation {c.generation}: its old config "
                      f"{c.old_digest[:12]} is now in the store (from {args.supply})")
            if not filled:
                print(f"the changes that left config {cfg.digest()[:12]} hold it already; nothing was written")
            runs = [r for r in runs if any(c.old_digest == cfg.digest() for c in store.config_changes(r.id))]
        for run in runs:
            print("\n".join(ch.describe(run, ch.changes(store, run))))
    return 0


# --------------------------------------------------------------------------------------------
# Parser


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add plot, filmstrip, animate, replay, export, report, progress, verify and config-history to the demewalk
    subcommands."""
    p = sub.add_parser("plot", help="Figure 6: mean score per deme by generation, and the highest deme")
    add_run_args(p)
    p.add_argument("--out", default="deme-scores.png", metavar="FILE", help="PNG, SVG or PDF (by extension)")
    p.add_argument("--deme", type=int, action="append", metavar="K", help="only these demes (repeatable)")
    p.set_defaults(func=cmd_plot)

    walk_cli.register(sub)  # filmstrip, animate, replay

    p = sub.add_parser("export", help="write a deme's best controller as a versioned JSON file")
    add_run_args(p)
    add_deme_generation_args(p)
    p.add_argument("--out", required=True, metavar="FILE", help="the controller file to write (JSON)")
    p.add_argument("--archive", metavar="FILE",
                   help="the run's archive (demewalk archive), named with its SHA-256 in the file's provenance")
    p.add_argument("--select", type=positive_int, metavar="N",
                   help="choose among the deme's stored bests (one per generation) by N held-out trials on its "
                        "test instead of the latest in-run score: the most surviving the whole test, then mean "
                        "time survived, mean score, later generation; the file's provenance records it")
    p.add_argument("--select-seed", type=nonnegative_int, metavar="S",
                   help="seed of the selection's conditions (default 777); 555 is refused: it gives the "
                        "held-out test's own conditions (ladder-check --seed 555), so the test would no "
                        "longer be held out")
    p.add_argument("--since-generation", type=nonnegative_int, metavar="G0",
                   help="with --select: only the bests of generation G0 on (default: all)")
    p.add_argument("--candidates", type=positive_int, metavar="M",
                   help="with --select: try the M most recent bests at most (default 50)")
    p.add_argument("--processes", type=positive_int, metavar="P",
                   help="with --select: run the trials in P worker processes (default 1: this one)")
    p.add_argument("--finalists", type=positive_int, metavar="K",
                   help="with --select: a second round: the first round's K best are tried again under more "
                        "held-out conditions of the same seed (--final-conditions), and the one that does best "
                        "on both rounds' conditions is chosen")
    p.add_argument("--final-conditions", type=positive_int, metavar="M",
                   help=f"with --finalists: the second round's conditions (default {DEFAULT_FINAL_CONDITIONS}), "
                        "those after the first round's N")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("report", help="an HTML report of the run: index.html and its images in DIR; of several "
                       "runs, a page comparing them with each run's own report beside it")
    p.add_argument("db", nargs="+", metavar="DB", help="the run's SQLite database; several: the runs side by side")
    p.add_argument("--run", metavar="NAME", help="run name inside each file (default: its only run)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write the report into")
    p.add_argument("--rows", type=positive_int, default=3, help="filmstrip rows: the highest demes with a best")
    p.add_argument("--frames", type=positive_int, default=8, help="filmstrip frames per row")
    p.add_argument("--comparison-only", action="store_true",
                   help="of several runs, only the page comparing them (no simulation), not each run's own report")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("progress", help="the best individual's time survived in the whole task, over evaluations")
    p.add_argument("db", nargs="+", metavar="DB", help="run databases (one curve each)")
    p.add_argument("--run", metavar="NAME", help="run name inside each file (default: its only run)")
    p.add_argument("--every", type=positive_int, default=10, metavar="N", help="try every N-th generation (default 10)")
    p.add_argument("--trials", type=positive_int, default=5, metavar="N", help="held-out trials per try (default 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the held-out trial conditions (default 0)")
    p.add_argument("--out", metavar="FILE", help="also plot the curves (PNG, SVG or PDF)")
    p.add_argument("--csv", metavar="FILE", help="also write the points as CSV")
    p.set_defaults(func=cmd_progress)

    p = sub.add_parser("verify", help="re-evaluate stored evaluations, compare them bit for bit (exit 1 if any differ)")
    add_run_args(p)
    p.add_argument("--every", type=positive_int, default=10, metavar="N",
                   help="check every N-th generation (default 10)")
    p.add_argument("--limit", type=positive_int, metavar="N", help="stop after N evaluations")
    p.set_defaults(func=cmd_verify)


    p = sub.add_parser("config-history", help="a run's config changes and what each changed; --supply a config "
                                              "the store lost")
    p.add_argument("db", metavar="DB", help="the run's SQLite database")
    p.add_argument("--run", metavar="NAME", help="run name inside the file (default: every run)")
    p.add_argument("--supply", metavar="FILE",
                   help="a config (JSON, as demewalk config prints it, or an exported controller file): fill it in "
                        "as the old config of every change that left a config of its digest and lost it")
    p.set_defaults(func=cmd_config_history)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one of these commands alone: python -m demewalk.master.viz_cli plot DB ..."""
    parser = argparse.ArgumentParser(prog="demewalk", description="Show a demewalk run.")
    register(parser.add_subparsers(dest="command", required=True, metavar="COMMAND"))
    return run_command(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
