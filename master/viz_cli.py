"""The commands that show a run: plot, filmstrip, animate, replay, export, report, progress, verify.

`register(subparsers)` adds them to the `demewalk` parser; `python -m master.viz_cli ...` runs them
alone. Each reads a run's SQLite database (`--run NAME` picks a run, default the file's first).
Expected failures (no such run, deme or generation; a foreign file; a format that cannot be
written) print one line on stderr and exit with 2. Heavy modules are imported inside the handlers,
so that registering the commands costs nothing.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Final, TextIO

from common.argtypes import positive_float, positive_int

if TYPE_CHECKING:
    from master.export import Best
    from master.store import RunRecord, Store
    from worker.render import Camera, WalkRecord

Handler = Callable[[argparse.Namespace], int]
IMAGE_SUFFIXES: Final = (".png", ".jpg", ".jpeg", ".webp")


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


def _guarded(handler: Handler) -> Handler:
    """Turn the expected errors into one line on stderr and exit code 2."""
    @functools.wraps(handler)
    def run(args: argparse.Namespace) -> int:
        from common.config import ConfigError
        from master.export import VizError
        from master.store import StoreError
        from worker.render import RenderError

        try:
            return handler(args)
        except (VizError, RenderError, StoreError, ConfigError) as err:
            print(f"demewalk {args.command}: {err}", file=sys.stderr)
            return 2
    return run


def _open(args: argparse.Namespace) -> tuple[Store, RunRecord]:
    from master.export import open_store, pick_run

    store = open_store(args.db)
    try:
        return store, pick_run(store, args.run)
    except BaseException:
        store.close()
        raise


def _check_image_path(path: Path) -> None:
    from master.export import VizError

    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise VizError(f"cannot write a filmstrip as {path.name!r}: use one of {', '.join(IMAGE_SUFFIXES)}")


def _camera(args: argparse.Namespace) -> Camera:
    from worker.render import Camera

    return Camera(args.width, args.height)


def _default_demes(store: Store, run: RunRecord, n: int) -> list[int]:
    """The n highest demes that have a stored best, highest first."""
    from master.export import VizError, demes_with_best

    have = demes_with_best(store, run)
    if not have:
        raise VizError(f"run {run.name!r} has no stored best in any deme yet (it is at generation "
                       f"{run.generation}); run it further with demewalk run")
    return have[-n:][::-1]


def _warn(lines: Sequence[str]) -> None:
    for line in lines:
        print(f"demewalk: warning: {line}", file=sys.stderr)


def _controller_walks(args: argparse.Namespace, demes: Sequence[int] | None) -> tuple[list[WalkRecord], list[str]]:
    """Walk records and row labels for --controller files (no database): each file on each deme's test.

    demes None: the whole task (the last deme). The trial condition is --seed, or the file's first
    trial seed, so that the file's own deme replays the trial it was scored on.
    """
    from master.export import VizError, read_controller
    from worker.render import RenderError, record_walk
    from worker.trial import TrialRunner

    if args.db is not None:
        raise VizError("give a database or --controller FILE, not both")
    records: list[WalkRecord] = []
    labels: list[str] = []
    for path in args.controller:
        ctrl = read_controller(path)
        prov = ctrl.provenance
        seeds = prov.get("trial_seeds") or [0]
        seed = int(args.seed if args.seed is not None else seeds[0])
        with TrialRunner(ctrl.config) as runner:
            last = len(runner.tests) - 1
            for deme in demes if demes else [last]:
                if not 0 <= deme <= last:
                    raise RenderError(f"deme {deme} is outside the ladder 0..{last} of {path!r}")
                records.append(record_walk(runner, ctrl.genome, deme, seed))
                origin = (f"run {prov.get('run')}, generation {prov.get('generation')}, deme {prov.get('deme')}"
                          if prov else Path(path).name)
                labels.append(f"{Path(path).name} on deme {deme}" + (" (whole task)" if deme == last else "")
                              + f" [{origin}]")
    return records, labels


def _one_controller(args: argparse.Namespace) -> None:
    from master.export import VizError

    if len(args.controller) != 1:
        raise VizError(f"{args.command} shows one controller; got {len(args.controller)} --controller files")


def _stored_best(args: argparse.Namespace) -> Best:
    """The deme's best from the database (--deme is required without --controller)."""
    from master.export import VizError, pick_best

    if args.db is None:
        raise VizError("give the run's database, or --controller FILE")
    if str(args.db).endswith(".json"):
        raise VizError(f"{args.db!r} looks like a controller file; show it with --controller {args.db}")
    if args.deme is None:
        raise VizError("--deme K is required with a database")
    store, run = _open(args)
    with store:
        return pick_best(store, run, args.deme, args.generation)


# --------------------------------------------------------------------------------------------
# Handlers


@_guarded
def cmd_plot(args: argparse.Namespace) -> int:
    from master.plots import check_figure_path, plot_run

    out = Path(args.out)
    check_figure_path(out)
    store, run = _open(args)
    with store:
        plot_run(store, run, out, args.deme or None)
    print(f"wrote {out}")
    return 0


@_guarded
def cmd_filmstrip(args: argparse.Namespace) -> int:
    from master.export import pick_best
    from master.report import differences, record_bests
    from worker.render import FilmRow, filmstrip

    out = Path(args.out)
    _check_image_path(out)
    camera = _camera(args)
    t0 = time.perf_counter()
    if args.controller:
        records, labels = _controller_walks(args, args.deme)
    else:
        store, run = _open(args)
        with store:
            demes = args.deme or _default_demes(store, run, 3)
            bests = [pick_best(store, run, d, args.generation) for d in demes]
        t0 = time.perf_counter()
        records = record_bests(bests)
        _warn(differences(bests, records))
        labels = [b.label for b in bests]
    rows = [FilmRow(rec, label) for rec, label in zip(records, labels, strict=True)]
    t1 = time.perf_counter()
    sheet = filmstrip(rows, camera, args.frames, functools.partial(StderrProgress(), "filmstrip"))
    t2 = time.perf_counter()
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    n = len(rows) * args.frames
    print(f"wrote {out} ({sheet.size[0]}x{sheet.size[1]} px, {len(rows)} rows): simulated in {t1 - t0:.2f} s, "
          f"{n} frames drawn in {t2 - t1:.2f} s ({1000 * (t2 - t1) / n:.1f} ms a frame)")
    return 0


@_guarded
def cmd_animate(args: argparse.Namespace) -> int:
    from master.report import differences, record_bests
    from worker.render import animation_frames, check_animation_path, write_animation

    out = Path(args.out)
    check_animation_path(out)
    camera = _camera(args)
    t0 = time.perf_counter()
    if args.controller:
        _one_controller(args)
        (record,), (label,) = _controller_walks(args, None if args.deme is None else [args.deme])
    else:
        best = _stored_best(args)
        t0 = time.perf_counter()
        (record,) = record_bests([best])
        _warn(differences([best], [record]))
        label = best.label
    t1 = time.perf_counter()
    frames, frame_ms = animation_frames(record, camera, args.frame_ms / 1000.0, label,
                                        functools.partial(StderrProgress(), "animation"))
    t2 = time.perf_counter()
    write_animation(frames, out, frame_ms)
    print(f"wrote {out} ({len(frames)} frames of {frame_ms} ms, {camera.width_px}x{camera.height_px} px): "
          f"simulated in {t1 - t0:.2f} s, drawn in {t2 - t1:.2f} s "
          f"({1000 * (t2 - t1) / len(frames):.1f} ms a frame), written in {time.perf_counter() - t2:.2f} s")
    return 0


@_guarded
def cmd_replay(args: argparse.Namespace) -> int:
    from master.report import differences, record_bests
    from worker.render import replay_gui, require_display

    # Checked before opening anything, so the advice is the same whatever the database holds.
    source = f"--controller {args.controller[0]}" if args.controller else args.db
    require_display(f"demewalk animate {source} --deme {args.deme} --out walk.gif")
    if args.controller:
        _one_controller(args)
        (record,), (label,) = _controller_walks(args, None if args.deme is None else [args.deme])
        replay_gui(record, speed=args.speed)
        print(f"{label}: this trial scored {record.result.total:.4f}")
        return 0
    best = _stored_best(args)
    (record,) = record_bests([best])
    _warn(differences([best], [record]))
    replay_gui(record, speed=args.speed)
    print(f"{best.label}: this trial scored {record.result.total:.4f} "
          f"(stored: {best.evaluation.trials[0].total:.4f})")
    return 0


@_guarded
def cmd_export(args: argparse.Namespace) -> int:
    from master.export import export_controller, pick_best

    store, run = _open(args)
    with store:
        best = pick_best(store, run, args.deme, args.generation)
    extra: dict[str, object] = {}
    if args.archive:
        from master.archive import describe_archive
        from master.export import VizError

        # The archive the run was continued from: the file then says where its genome can be found again.
        info = describe_archive(args.archive)
        if info.run_name != run.name:
            raise VizError(f"{args.archive!r} holds run {info.run_name!r}, not {run.name!r}")
        extra = {"archive": Path(args.archive).name, "archive_sha256": info.sha256,
                 "archive_generation": info.generation}
    out = export_controller(best, args.out, provenance=extra)
    print(f"wrote {out}: {best.label}, individual {best.individual.id} of run {run.name!r}")
    return 0


@_guarded
def cmd_report(args: argparse.Namespace) -> int:
    from master.report import build_report

    out = Path(args.out)
    store, run = _open(args)
    with store:
        index, times = build_report(store, run, out, n_rows=args.rows, n_frames=args.frames,
                                    progress=StderrProgress())
    print(f"wrote {index} in {times.total_s:.1f} s (figure {times.figure_s:.1f} s, simulation "
          f"{times.record_s:.1f} s, filmstrip {times.filmstrip_s:.1f} s, animation {times.animation_s:.1f} s)")
    return 0


@_guarded
def cmd_progress(args: argparse.Namespace) -> int:
    from master.export import open_store, pick_run
    from master.plots import check_figure_path
    from master.progress import ProgressPoint, progress_figure, run_progress, write_csv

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


@_guarded
def cmd_verify(args: argparse.Namespace) -> int:
    from master.verify import Check, verify_run

    store, run = _open(args)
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


# --------------------------------------------------------------------------------------------
# Parser


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("db", metavar="DB", help="the run's SQLite database")
    p.add_argument("--run", metavar="NAME", help="run name inside the file (default: its first run)")


def _deme_generation(p: argparse.ArgumentParser, required: bool = True) -> None:
    if required:
        p.add_argument("--deme", type=int, required=True, metavar="K", help="the deme whose best individual to use")
    else:
        p.add_argument("--deme", type=int, metavar="K",
                       help="the deme whose best to use; with --controller, the deme test to do (default: "
                            "the whole task)")
    p.add_argument("--generation", type=int, metavar="G",
                   help="its best at generation G (default: the latest generation with a stored best)")


def _walk_source(p: argparse.ArgumentParser) -> None:
    """A database's bests, or exported controller files with no database."""
    p.add_argument("db", nargs="?", metavar="DB", help="the run's SQLite database (or give --controller)")
    p.add_argument("--run", metavar="NAME", help="run name inside the file (default: its first run)")
    p.add_argument("--controller", action="append", default=[], metavar="FILE",
                   help="an exported controller (demewalk export, or common/data/walker.json) instead of a database")
    p.add_argument("--seed", type=int, metavar="S",
                   help="with --controller: the trial condition (default: the file's first trial seed)")


def _size(p: argparse.ArgumentParser, w: int, h: int) -> None:
    p.add_argument("--width", type=positive_int, default=w, help=f"frame width, px (default {w})")
    p.add_argument("--height", type=positive_int, default=h, help=f"frame height, px (default {h})")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add plot, filmstrip, animate, replay, export, report, progress and verify to the demewalk subcommands."""
    p = sub.add_parser("plot", help="Figure 6: mean score per deme by generation, and the highest deme")
    _common(p)
    p.add_argument("--out", default="deme-scores.png", metavar="FILE", help="PNG, SVG or PDF (by extension)")
    p.add_argument("--deme", type=int, action="append", metavar="K", help="only these demes (repeatable)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("filmstrip", help="Figure 7: frames of the best of some demes walking their tests")
    _walk_source(p)
    p.add_argument("--deme", type=int, action="append", metavar="K",
                   help="a row for this deme's best (repeatable; default: the three highest with a best); with "
                        "--controller, a row per deme test (default: the whole task)")
    p.add_argument("--generation", type=int, metavar="G",
                   help="the best at generation G (default: each deme's latest with a stored best)")
    p.add_argument("--frames", type=positive_int, default=8, help="frames per row (default 8)")
    _size(p, 240, 180)
    p.add_argument("--out", default="filmstrip.png", metavar="FILE", help="PNG, JPEG or WebP (by extension)")
    p.set_defaults(func=cmd_filmstrip)

    p = sub.add_parser("animate", help="an animation of a deme's best walking, at real speed")
    _walk_source(p)
    _deme_generation(p, required=False)
    p.add_argument("--frame-ms", type=positive_float, default=40.0, help="time between frames, ms (default 40)")
    _size(p, 320, 240)
    p.add_argument("--out", default="walk.gif", metavar="FILE", help="walk.gif, or .mp4 if ffmpeg is installed")
    p.set_defaults(func=cmd_animate)

    p = sub.add_parser("replay", help="a deme's best walking in PyBullet's GUI (needs a display)")
    _walk_source(p)
    _deme_generation(p, required=False)
    p.add_argument("--speed", type=positive_float, default=1.0, help="times real speed (default 1)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("export", help="write a deme's best controller as a versioned JSON file")
    _common(p)
    _deme_generation(p)
    p.add_argument("--out", required=True, metavar="FILE", help="the controller file to write (JSON)")
    p.add_argument("--archive", metavar="FILE",
                   help="the run's archive (demewalk archive), named with its SHA-256 in the file's provenance")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("report", help="an HTML report of the run: index.html and its images in DIR")
    _common(p)
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write the report into")
    p.add_argument("--rows", type=positive_int, default=3, help="filmstrip rows: the highest demes with a best")
    p.add_argument("--frames", type=positive_int, default=8, help="filmstrip frames per row")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("progress", help="the best individual's time survived in the whole task, over evaluations")
    p.add_argument("db", nargs="+", metavar="DB", help="run databases (one curve each)")
    p.add_argument("--run", metavar="NAME", help="run name inside each file (default: its first run)")
    p.add_argument("--every", type=positive_int, default=10, metavar="N", help="try every N-th generation (default 10)")
    p.add_argument("--trials", type=positive_int, default=5, metavar="N", help="held-out trials per try (default 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the held-out trial conditions (default 0)")
    p.add_argument("--out", metavar="FILE", help="also plot the curves (PNG, SVG or PDF)")
    p.add_argument("--csv", metavar="FILE", help="also write the points as CSV")
    p.set_defaults(func=cmd_progress)

    p = sub.add_parser("verify", help="re-evaluate stored evaluations, compare them bit for bit (exit 1 if any differ)")
    _common(p)
    p.add_argument("--every", type=positive_int, default=10, metavar="N",
                   help="check every N-th generation (default 10)")
    p.add_argument("--limit", type=positive_int, metavar="N", help="stop after N evaluations")
    p.set_defaults(func=cmd_verify)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one of these commands alone: python -m master.viz_cli plot DB ..."""
    parser = argparse.ArgumentParser(prog="demewalk", description="Show a demewalk run.")
    register(parser.add_subparsers(dest="command", required=True, metavar="COMMAND"))
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
