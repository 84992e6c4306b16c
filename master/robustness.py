"""How far a walker's walk carries: whole-task survival across floors and across walk lengths (issue 28).

Two measurements of one genome on held-out conditions (common/seeding.held_out_seeds: no run and no
selection draws them), each a list of points:

* floor: the paper's three-step task (its ladder's last test: the walk and all its balance
  extensions, whatever walk the genome's run had grown to) with the combined floor friction mu
  fixed at each listed value;
* walk: the same last test, the walk then balance to its end, on walks of each listed number of
  full middle steps (`trajectory.n_middle_steps`, with `evolution.n_demes` to match), at the genome's
  own floor. The middle networks repeat, so any walker can be asked to walk any odd length.

Both run under the genome's own config with what a robust run may draw per trial switched off: no
friction range, no payload, no latency. So every genome meets the same conditions and a point is
the task alone, changed in the one way the point names. mu is set as Bullet combines it: the
ground's lateral friction mu / world.foot_friction, as the issue's table did.

A point costs its conditions' trials, each a fresh pre-walk phase and the test: 20 conditions of
the three-step task took 11-12 s of one core for the shipped walker on the floors it walks on and
about 8 s for the zero genome, which falls at about 2 s (docs/robustness.json, cpu_s). The command
writes its JSON after every point, so a grid cut short keeps what it measured; a second call with
other genomes or points merges into the same file.

    python -m demewalk.master.robustness measure --genome walker --mu 0.3,0.81,2.0 --steps 3,5,7 \
        --conditions 20 --seed 555 --out docs/robustness.json
    python -m demewalk.master.robustness plot docs/robustness.json --out-dir docs/img
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.deme_tests import deme_tests
from demewalk.master.export import VizError

#: The seed and number of the held-out conditions that judge the issue's targets.
TARGET_SEED: Final = 555
TARGET_CONDITIONS: Final = 20
#: The paper's task: three full steps in the middle of the walk (1.2 m).
TASK_MIDDLE_STEPS: Final = 3
#: The JSON's format name, so a plot never reads another file by mistake.
FORMAT: Final = "demewalk-robustness"


@dataclass(frozen=True, slots=True)
class Point:
    """One measured point: a floor (mu) or a walk length, and how the genome fared on it."""

    kind: str  # "floor" or "walk"
    mu: float  # combined floor friction (ground x foot)
    n_middle_steps: int
    distance_m: float  # how far the whole walk carries the body, m
    test_length_s: float  # the ladder's last test: walk and all balance extensions, s
    survived_whole: float  # share of conditions in which the whole test was survived
    mean_time_s: float  # mean time survived of the test, s
    stance_slip_m: float  # mean slip of a stance foot per stance phase, m
    stance_slip_max_m: float  # the most in one stance phase, m
    n_conditions: int
    wall_s: float  # wall time of the point, s (loaded machines vary: a cost, not a result)
    cpu_s: float  # CPU time of this process for the point, s


def plain_task(cfg: RunConfig) -> RunConfig:
    """cfg with nothing drawn per trial beyond the paper's push and stance: no friction range, payload
    or latency (the conditions every genome is measured under), and a walk that does not grow."""
    return apply_overrides(cfg, ["trial.friction_min=null", "trial.friction_max=null",
                                 "trial.payload_kg_min=0", "trial.payload_kg_max=0",
                                 "trial.latency_s_min=0", "trial.latency_s_max=0",
                                 "evolution.grow_to_middle_steps=0"])


def on_floor(cfg: RunConfig, mu: float) -> RunConfig:
    """The paper's three-step task under cfg (whatever walk cfg's run had grown to) on a floor of
    combined friction mu (ground x foot)."""
    base = with_walk(cfg, TASK_MIDDLE_STEPS)
    return apply_overrides(base, [f"world.ground_friction={mu / base.world.foot_friction!r}"])


def with_walk(cfg: RunConfig, n_middle_steps: int) -> RunConfig:
    """cfg's plain task on a walk of n_middle_steps full steps (odd), with the ladder to match."""
    base = plain_task(cfg)
    longer = base.trajectory.model_copy(update={"n_middle_steps": n_middle_steps})
    n = len(deme_tests(base.trial, longer.duration_s))
    return apply_overrides(base, [f"trajectory.n_middle_steps={n_middle_steps}", f"evolution.n_demes={n}"])


def measure_point(kind: str, cfg: RunConfig, genome: npt.NDArray[np.float32] | None, n_conditions: int,
                  seed: int) -> Point:
    """The genome on cfg's last deme test (the whole walk and its balance) over held-out conditions."""
    from demewalk.master.ladder_check import check_ladder

    last = cfg.evolution.n_demes - 1
    t0, c0 = time.perf_counter(), time.process_time()
    (row,) = check_ladder(cfg, genome, [last], n_conditions, seed)
    return Point(
        kind=kind, mu=round(cfg.world.ground_friction * cfg.world.foot_friction, 9),
        n_middle_steps=cfg.trajectory.n_middle_steps, distance_m=cfg.trajectory.forward_distance_m,
        test_length_s=row.test_length_s, survived_whole=row.survived_whole, mean_time_s=row.mean_time_s,
        stance_slip_m=row.stance_slip_m or 0.0, stance_slip_max_m=row.stance_slip_max_m or 0.0,
        n_conditions=n_conditions, wall_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0,
    )


def measure(cfg: RunConfig, genome: npt.NDArray[np.float32] | None, mus: Sequence[float],
            steps: Sequence[int], n_conditions: int = TARGET_CONDITIONS, seed: int = TARGET_SEED,
            on_point: Callable[[Point], None] | None = None) -> list[Point]:
    """The floor points (the three-step task at each mu) then the walk points (each walk length at
    the genome's own floor), each reported to on_point as it is measured."""
    out: list[Point] = []
    jobs = [("floor", on_floor(cfg, mu)) for mu in mus] + [("walk", with_walk(cfg, n)) for n in steps]
    for kind, point_cfg in jobs:
        point = measure_point(kind, point_cfg, genome, n_conditions, seed)
        out.append(point)
        if on_point is not None:
            on_point(point)
    return out


def merge(doc: dict[str, Any], name: str, cfg: RunConfig, point: Point) -> dict[str, Any]:
    """doc with point added under genome `name`, replacing an earlier point of the same kind and value
    measured on the same conditions."""
    entry = doc.setdefault("genomes", {}).setdefault(name, {"config_digest": cfg.digest(), "points": []})
    key = (point.kind, point.mu if point.kind == "floor" else point.n_middle_steps, point.n_conditions)
    entry["points"] = [p for p in entry["points"]
                       if (p["kind"], p["mu"] if p["kind"] == "floor" else p["n_middle_steps"],
                           p["n_conditions"]) != key] + [asdict(point)]
    entry["points"].sort(key=lambda p: (p["kind"], p["mu"], p["n_middle_steps"]))
    return doc


def _load_doc(path: Path, seed: int) -> dict[str, Any]:
    if not path.is_file():
        return {"format": FORMAT, "seed": seed, "genomes": {}}
    doc = json.loads(path.read_text())
    if doc.get("format") != FORMAT:
        raise ValueError(f"{path} is not a {FORMAT} file")
    if doc.get("seed") != seed:
        raise ValueError(f"{path} holds conditions of seed {doc.get('seed')}, not {seed}: use another --out")
    return dict(doc)


def _genome(name: str, overrides: Sequence[str]) -> tuple[RunConfig, npt.NDArray[np.float32] | None]:
    """The config and genome a name means: 'zero' is the suggested walk alone under the default config
    (the shipped walker's), anything else a controller file or name (`walker`, `walker-robust`)."""
    if name == "zero":
        cfg = RunConfig()
        return (apply_overrides(cfg, list(overrides)) if overrides else cfg), None
    from demewalk.master.export import controller_path, load_controller

    cfg, genome = load_controller(controller_path(name))
    return (apply_overrides(cfg, list(overrides)) if overrides else cfg), genome


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def _row(p: Point) -> str:
    return (f"{p.kind:>5} {p.mu:>5.2f} {p.n_middle_steps:>5} {p.distance_m:>6.1f} {p.test_length_s:>6.1f} "
            f"{p.survived_whole:>6.0%} {p.mean_time_s:>7.2f} {p.stance_slip_m:>7.4f} {p.stance_slip_max_m:>7.4f} "
            f"{p.wall_s:>7.1f} {p.cpu_s:>7.1f}")


def _measure_argv(args: argparse.Namespace) -> list[str]:
    """The measure command's arguments as given, in one canonical order (for the file's record)."""
    out = ["--genome", args.genome]
    if args.mu:
        out += ["--mu", ",".join(f"{m:g}" for m in args.mu)]
    if args.steps:
        out += ["--steps", ",".join(str(n) for n in args.steps)]
    out += ["--conditions", str(args.conditions), "--seed", str(args.seed)]
    for kv in args.overrides:
        out += ["--set", kv]
    if args.out:
        out += ["--out", args.out]
    return out


def _cmd_measure(args: argparse.Namespace) -> int:
    cfg, genome = _genome(args.genome, args.overrides)
    out = Path(args.out) if args.out else None
    doc = _load_doc(out, args.seed) if out else {}
    load = os.getloadavg()[0]
    command = " ".join(["nice -n 10 demewalk robustness measure", *_measure_argv(args)])
    print(f"genome {args.genome} (config {cfg.digest()[:12]}), {args.conditions} held-out conditions of seed "
          f"{args.seed}; load average {load:.2f}")
    print(f"{'kind':>5} {'mu':>5} {'steps':>5} {'dist m':>6} {'test s':>6} {'whole':>6} {'mean s':>7} "
          f"{'slip/st':>7} {'max/st':>7} {'wall s':>7} {'cpu s':>7}")

    def show(p: Point) -> None:
        print(_row(p), flush=True)
        if out is not None:
            merge(doc, args.genome, cfg, p)
            # Every command that measured into the file, once each: the file says how it was made.
            commands = doc.setdefault("commands", [])
            if command not in commands:
                commands.append(command)
            tmp = out.with_suffix(".tmp")
            tmp.write_text(json.dumps(doc, indent=1) + "\n")
            tmp.replace(out)

    if args.conditions < cfg.trial.n_trials:  # a point's conditions are its trials, n_trials at a time
        raise VizError(f"--conditions must be at least trial.n_trials={cfg.trial.n_trials}, got {args.conditions}")
    points = measure(cfg, genome, args.mu, args.steps, args.conditions, args.seed, on_point=show)
    if args.json:
        print(json.dumps([asdict(p) for p in points]))
    return 0


def plot(doc: dict[str, Any], out_dir: Path) -> list[Path]:
    """The two plots of docs/results.md from a measurement file: survival against mu (every genome
    measured on floors) and survival against the walk's full steps (every genome measured on walks)."""
    from matplotlib.figure import Figure

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for kind, x_key, xlabel, name in (
        ("floor", "mu", "combined floor friction μ (ground × foot)", "robustness-friction.png"),
        ("walk", "n_middle_steps", "full steps in the middle of the walk", "robustness-steps.png"),
    ):
        fig = Figure(figsize=(6.0, 3.6), dpi=100)
        ax = fig.add_subplot()
        for genome, entry in sorted(doc["genomes"].items()):
            pts = sorted((p for p in entry["points"] if p["kind"] == kind), key=lambda p: p[x_key])
            if pts:
                ax.plot([p[x_key] for p in pts], [100 * p["survived_whole"] for p in pts], marker="o",
                        label=f"{genome}")
        ax.axhline(80, color="0.6", linestyle="--", linewidth=0.8)
        if kind == "floor":
            ax.axvline(0.81, color="0.8", linewidth=0.8)
            ax.set_xlim(0.0, 2.1)
        ax.set_ylim(-5, 105)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("whole test survived, %")
        what = "the three-step task on other floors" if kind == "floor" else "longer walks at μ = 0.81"
        ax.set_title(f"{what}: held-out conditions, seed {doc.get('seed')}", fontsize=9)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out_dir / name
        fig.savefig(path)
        written.append(path)
    return written


def _cmd_plot(args: argparse.Namespace) -> int:
    try:
        doc = json.loads(Path(args.file).read_text())
    except (OSError, ValueError) as err:
        raise VizError(f"cannot read {args.file}: {err}") from None
    if doc.get("format") != FORMAT:
        raise VizError(f"{args.file} is not a {FORMAT} file")
    for path in plot(doc, Path(args.out_dir)):
        print(path)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `robustness measure|plot` to demewalk's command line."""
    top = sub.add_parser("robustness", help="a walker's whole-task survival across floors and walk lengths, on "
                         "held-out conditions: measure (a table and JSON), plot (docs/results.md's two plots)")
    rsub = top.add_subparsers(dest="robustness_command", required=True)
    p = rsub.add_parser("measure", help="survival across floors and walk lengths, as a table and JSON")
    p.add_argument("--genome", default="walker", help="controller file or name ('walker', 'walker-robust'), or 'zero'")
    p.add_argument("--mu", type=_floats, default=[], metavar="LIST", help="floor frictions, e.g. 0.3,0.81,2.0")
    p.add_argument("--steps", type=_ints, default=[], metavar="LIST", help="middle step counts (odd), e.g. 3,5,31")
    p.add_argument("--conditions", type=int, default=TARGET_CONDITIONS, help="held-out conditions per point")
    p.add_argument("--seed", type=int, default=TARGET_SEED, help="seed of the held-out conditions")
    p.add_argument("--out", help="JSON file the points are merged into, written after every point")
    p.add_argument("--json", action="store_true", help="end with the points as one JSON line")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="change a field of the genome's config (repeatable)")
    p.set_defaults(func=_cmd_measure)
    p = rsub.add_parser("plot", help="draw the two plots of docs/results.md from a measurement file")
    p.add_argument("file")
    p.add_argument("--out-dir", default="docs/img")
    p.set_defaults(func=_cmd_plot)


def main(argv: Sequence[str] | None = None) -> int:
    """`demewalk robustness measure|plot ...`, also `python -m demewalk.master.robustness measure|plot ...`."""
    from demewalk.common.cli_args import OneLineParser
    from demewalk.master.cli_support import run_command

    parser = OneLineParser(prog="demewalk")
    register(parser.add_subparsers(dest="command", required=True))
    return run_command(parser.parse_args(["robustness", *(sys.argv[1:] if argv is None else argv)]))


if __name__ == "__main__":
    raise SystemExit(main())
