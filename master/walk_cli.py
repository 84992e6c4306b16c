"""The commands that show a controller walking: filmstrip, animate and replay.

Each walks a deme's stored best from a run's database, or exported controller files with no
database (--controller FILE), simulating it again on its deme's test and drawing what it does.
`register(subparsers)` adds them to the `demewalk` parser (viz_cli mounts them with the other
results commands). Expected failures print one line on stderr and exit with 2 (cli_support).
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Final

from demewalk.common.argtypes import positive_float, positive_int
from demewalk.master.cli_support import StderrProgress, add_deme_generation_args, open_run
from demewalk.worker import simulate

if TYPE_CHECKING:
    from demewalk.master.export import Best
    from demewalk.master.store import RunRecord, Store

IMAGE_SUFFIXES: Final = (".png", ".jpg", ".jpeg", ".webp")


def _check_image_path(path: Path) -> None:
    from demewalk.master.export import VizError

    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise VizError(f"cannot write a filmstrip as {path.name!r}: use one of {', '.join(IMAGE_SUFFIXES)}")


def _camera(args: argparse.Namespace) -> simulate.Camera:
    return simulate.Camera(args.width, args.height)


def _default_demes(store: Store, run: RunRecord, n: int) -> list[int]:
    """The n highest demes that have a stored best, highest first."""
    from demewalk.master.export import VizError, demes_with_best

    have = demes_with_best(store, run)
    if not have:
        raise VizError(f"run {run.name!r} has no stored best in any deme yet (it is at generation "
                       f"{run.generation}); run it further with demewalk run")
    return have[-n:][::-1]


def _warn(lines: Sequence[str]) -> None:
    for line in lines:
        print(f"demewalk: warning: {line}", file=sys.stderr)


def _controller_walks(
    args: argparse.Namespace, demes: Sequence[int] | None
) -> tuple[list[simulate.WalkRecord], list[str]]:
    """Walk records and row labels for --controller files (no database): each file on each deme's test.

    demes None: the whole task (the last deme). The trial condition is --seed, or the file's first
    trial seed, so that the file's own deme replays the trial it was scored on.
    """
    from demewalk.master.export import VizError, controller_path, read_controller
    from demewalk.master.genome_cli import controller_config

    if args.db is not None:
        raise VizError("give a database or --controller FILE, not both")
    overrides = getattr(args, "overrides", None) or []
    records: list[simulate.WalkRecord] = []
    labels: list[str] = []
    for name in args.controller:
        path = controller_path(name)
        ctrl = read_controller(path)
        prov = ctrl.provenance
        seeds = prov.get("trial_seeds") or [0]
        seed = int(args.seed if args.seed is not None else seeds[0])
        with simulate.trial_runner(controller_config(name, ctrl.config, overrides)) as runner:
            last = len(runner.tests) - 1
            for deme in demes if demes else [last]:
                if not 0 <= deme <= last:
                    raise simulate.RenderError(f"deme {deme} is outside the ladder 0..{last} of {str(path)!r}")
                records.append(simulate.record_walk(runner, ctrl.genome, deme, seed))
                origin = (f"run {prov.get('run')}, generation {prov.get('generation')}, deme {prov.get('deme')}"
                          if prov else Path(path).name)
                labels.append(f"{Path(path).name} on deme {deme}" + (" (whole task)" if deme == last else "")
                              + f" [{origin}]")
    return records, labels


def _one_controller(args: argparse.Namespace) -> None:
    from demewalk.master.export import VizError

    if len(args.controller) != 1:
        raise VizError(f"{args.command} shows one controller; got {len(args.controller)} --controller files")


def _no_set_with_db(args: argparse.Namespace) -> None:
    from demewalk.master.export import VizError

    if getattr(args, "overrides", None):
        raise VizError("--set changes the config of a --controller file; a database's bests walk under the "
                       "config their generation ran under")


def _stored_best(args: argparse.Namespace) -> Best:
    """The deme's best from the database (--deme is required without --controller)."""
    from demewalk.master.export import VizError, pick_best

    if args.db is None:
        raise VizError("give the run's database, or --controller FILE")
    _no_set_with_db(args)
    if str(args.db).endswith(".json"):
        raise VizError(f"{args.db!r} looks like a controller file; show it with --controller {args.db}")
    if args.deme is None:
        raise VizError("--deme K is required with a database")
    store, run = open_run(args)
    with store:
        return pick_best(store, run, args.deme, args.generation)


# --------------------------------------------------------------------------------------------
# Handlers


def cmd_filmstrip(args: argparse.Namespace) -> int:
    from demewalk.master.export import pick_best
    from demewalk.master.report import differences, record_bests

    out = Path(args.out)
    _check_image_path(out)
    camera = _camera(args)
    t0 = time.perf_counter()
    if args.controller:
        records, labels = _controller_walks(args, args.deme)
    else:
        _no_set_with_db(args)
        store, run = open_run(args)
        with store:
            demes = args.deme or _default_demes(store, run, 3)
            bests = [pick_best(store, run, d, args.generation) for d in demes]
        t0 = time.perf_counter()
        records = record_bests(bests)
        _warn(differences(bests, records))
        labels = [b.label for b in bests]
    rows = [simulate.FilmRow(rec, label) for rec, label in zip(records, labels, strict=True)]
    t1 = time.perf_counter()
    sheet = simulate.filmstrip(rows, camera, args.frames, functools.partial(StderrProgress(), "filmstrip"))
    t2 = time.perf_counter()
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    n = len(rows) * args.frames
    print(f"wrote {out} ({sheet.size[0]}x{sheet.size[1]} px, {len(rows)} rows): simulated in {t1 - t0:.2f} s, "
          f"{n} frames drawn in {t2 - t1:.2f} s ({1000 * (t2 - t1) / n:.1f} ms a frame)")
    return 0


def cmd_animate(args: argparse.Namespace) -> int:
    from demewalk.master.report import differences, record_bests

    out = Path(args.out)
    simulate.check_animation_path(out)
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
    frames, frame_ms = simulate.animation_frames(record, camera, args.frame_ms / 1000.0, label,
                                        functools.partial(StderrProgress(), "animation"))
    t2 = time.perf_counter()
    simulate.write_animation(frames, out, frame_ms)
    print(f"wrote {out} ({len(frames)} frames of {frame_ms} ms, {camera.width_px}x{camera.height_px} px): "
          f"simulated in {t1 - t0:.2f} s, drawn in {t2 - t1:.2f} s "
          f"({1000 * (t2 - t1) / len(frames):.1f} ms a frame), written in {time.perf_counter() - t2:.2f} s")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from demewalk.master.report import differences, record_bests

    # Checked before opening anything, so the advice is the same whatever the database holds.
    source = f"--controller {args.controller[0]}" if args.controller else args.db
    simulate.require_display(f"demewalk animate {source} --deme {args.deme} --out walk.gif")
    if args.controller:
        _one_controller(args)
        (record,), (label,) = _controller_walks(args, None if args.deme is None else [args.deme])
        simulate.replay_gui(record, speed=args.speed)
        print(f"{label}: this trial scored {record.result.total:.4f}")
        return 0
    best = _stored_best(args)
    (record,) = record_bests([best])
    _warn(differences([best], [record]))
    simulate.replay_gui(record, speed=args.speed)
    print(f"{best.label}: this trial scored {record.result.total:.4f} "
          f"(stored: {best.evaluation.trials[0].total:.4f})")
    return 0


# --------------------------------------------------------------------------------------------
# Parser


def _walk_source(p: argparse.ArgumentParser) -> None:
    """A database's bests, or exported controller files with no database."""
    p.add_argument("db", nargs="?", metavar="DB", help="the run's SQLite database (or give --controller)")
    p.add_argument("--run", metavar="NAME", help="run name inside the file (default: its only run)")
    p.add_argument("--controller", action="append", default=[], metavar="FILE",
                   help="an exported controller (demewalk export), or 'walker' (the shipped walker) or "
                        "'walker-robust' (issue 28's, once shipped), instead of a database")
    p.add_argument("--seed", type=int, metavar="S",
                   help="with --controller: the trial condition (default: the file's first trial seed)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="with --controller: change one field of the file's config, e.g. --set trial.friction_min=0.4 "
                        "--set trial.friction_max=0.4 (repeatable)")


def _size(p: argparse.ArgumentParser, w: int, h: int) -> None:
    p.add_argument("--width", type=positive_int, default=w, help=f"frame width, px (default {w})")
    p.add_argument("--height", type=positive_int, default=h, help=f"frame height, px (default {h})")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add filmstrip, animate and replay to the demewalk subcommands."""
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
    add_deme_generation_args(p, required=False)
    p.add_argument("--frame-ms", type=positive_float, default=40.0, help="time between frames, ms (default 40)")
    _size(p, 320, 240)
    p.add_argument("--out", default="walk.gif", metavar="FILE", help="walk.gif, or .mp4 if ffmpeg is installed")
    p.set_defaults(func=cmd_animate)

    p = sub.add_parser("replay", help="a deme's best walking in PyBullet's GUI (needs a display)")
    _walk_source(p)
    add_deme_generation_args(p, required=False)
    p.add_argument("--speed", type=positive_float, default=1.0, help="times real speed (default 1)")
    p.set_defaults(func=cmd_replay)

