"""Which run and which config `demewalk run` and `demewalk master` work on (master/run_cmd.py drives it).

Which run: the one --run names; without --run, the file's only run, or a new run "main" in a
file that holds none (several runs and no --run is an error that lists them). Which config: a
run that exists is resumed with its stored config. --set alone is laid on that stored config
(on the defaults for a new run); --config FILE (with any --set laid on it) is the whole config
and replaces the stored one. A config that differs from the stored one is refused, naming the
changed fields, unless --allow-config-change; then the change is printed and recorded. A new run
may be founded by exported controllers (--seed-from), each genome in its deme. The process
options (run name, dispatch options, Zenoh endpoints) are checked here too, before anything starts.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TextIO

import numpy as np
import numpy.typing as npt
import zenoh

from demewalk.common.config import ConfigError, RunConfig, apply_overrides, describe_changes
from demewalk.common.genome import GenomeLayout
from demewalk.common.keys import KeyExprError, check_run_id
from demewalk.common.zconf import master_config, zenoh_reason
from demewalk.master.dispatch import POLICIES, DispatchOptions, check_fraction
from demewalk.master.engine import start_run, unfinished_generation
from demewalk.master.store import Store, StoreError

#: The name of the run a command starts in a file that holds none, when --run does not name one.
DEFAULT_RUN = "main"


def resolve_run_name(store: Store, name: str | None, out: TextIO = sys.stdout) -> str:
    """The run a command works on: `name` if given; else the file's only run, or DEFAULT_RUN in a
    file that holds none. A file of several runs and no name is refused, naming them
    (Store.only_run): a user who means one of them must not get a new run beside them. An only run of another name than
    DEFAULT_RUN is said in a line on out (for DEFAULT_RUN nothing is new to say)."""
    if name is not None:
        return name
    only = store.only_run("name the one to resume, or a new one to start, with --run NAME")
    if only is None:
        return DEFAULT_RUN
    if only.name != DEFAULT_RUN:
        print(f"no --run given: resuming {only.name!r}, the only run in {str(store.path)!r}", file=out)
    return only.name


def _laid_on(base: RunConfig, overrides: Sequence[str]) -> RunConfig:
    """base with the --set overrides, its robot file checked as the command line checks a config's."""
    cfg = apply_overrides(base, list(overrides))
    cfg.world.robot_file()
    return cfg


def open_or_start(
    store: Store,
    cfg: RunConfig | None,
    name: str,
    allow_change: bool,
    seed_from: Sequence[Path] = (),
    overrides: Sequence[str] = (),
    out: TextIO = sys.stdout,
) -> tuple[int, RunConfig]:
    """The run's id and config: resumed if the file has it, else started from cfg (or defaults).

    cfg: the whole config asked for (--config), or None for the stored one (the defaults for a new
    run); overrides: --set KEY=VALUE laid on that. A resumed run whose config would change is a
    ConfigError naming the changed fields, unless allow_change (then the change is printed on out;
    the engine records it). seed_from: controller files (`demewalk export`) whose genomes found a
    new run, each in its deme.
    """
    try:
        rec = store.run_by_name(name)
    except StoreError:
        rec = None
    if rec is None:
        cfg = cfg or RunConfig()
        if overrides:
            cfg = _laid_on(cfg, overrides)
        layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
        seeds = [_seed_genome(p, cfg, layout) for p in seed_from]
        run_id = start_run(store, cfg, layout, name, seeds=seeds)
        return run_id, cfg
    # A resume trusts the file: one damaged on disk must stop here, not carry on with wrong state.
    store.check_integrity()
    if seed_from:
        # The same command resumes the run it started; the seeds only ever found a new run.
        print(f"run {name!r} exists: resuming it, --seed-from is not used", file=sys.stderr)
    stored = rec.config()
    if overrides:
        cfg = _laid_on(cfg or stored, overrides)
    if cfg is None or cfg.digest() == stored.digest():
        return rec.id, stored
    changes = describe_changes(stored, cfg)
    if not allow_change:
        raise ConfigError(
            f"run {name!r} in {str(store.path)!r} was made with another config ({changes}). Resume without "
            "--config/--set, use another --run name, or pass --allow-config-change to change it (the change "
            "is recorded)"
        )
    if (why := unfinished_generation(store, rec)) is not None:
        raise ConfigError(why)
    old_layout = GenomeLayout.from_config(stored.trajectory, stored.network)
    new_layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    if old_layout.sizes != new_layout.sizes or stored.evolution.n_demes != cfg.evolution.n_demes:
        raise ConfigError(
            f"the new config changes the genome layout or the number of demes of run {name!r}; its stored "
            "genomes could not be used. Start a new run (--run NAME), or --seed-from an export of this one"
        )
    print(f"run {name!r}: config changed from generation {rec.generation} on (recorded): {changes}", file=out,
          flush=True)
    return rec.id, cfg


def _new_file_config(
    db: Path, cfg: RunConfig | None, overrides: Sequence[str]
) -> tuple[RunConfig | None, tuple[str, ...]]:
    """(cfg, overrides) to open db with. A file not there yet can only start a new run: its --set
    overrides are laid on cfg (or the defaults) now, so that a bad one stops before the file is made."""
    if not overrides or db.exists():
        return cfg, tuple(overrides)
    return _laid_on(cfg or RunConfig(), overrides), ()


def _seed_genome(path: Path, cfg: RunConfig, layout: GenomeLayout) -> tuple[npt.NDArray[np.float32], int]:
    """A controller file's genome and source deme, checked against this run's genome layout."""
    from demewalk.master.export import read_controller

    ctrl = read_controller(path)
    genome = ctrl.genome
    if genome.shape != (layout.n_weights,):
        raise ConfigError(f"{str(path)!r} holds {genome.size} weights; this run's genome has {layout.n_weights}")
    return genome, int(ctrl.provenance.get("deme", 0))


def _check_name(name: str) -> None:
    """ConfigError (one line, exit 2) for a run name that cannot be a key chunk."""
    try:
        check_run_id(name)
    except KeyExprError as err:
        raise ConfigError(f"--run: {err}") from None


def _dispatch_options(spot_check: float, on_mismatch: str, share_prewalks: bool, trial_jobs: str) -> DispatchOptions:
    """The dispatch options, or ConfigError (one line, exit 2) for a fraction outside [0, 1], an
    unknown policy or an unknown trial-job mode."""
    try:
        fraction = check_fraction(spot_check)
    except ValueError as err:
        raise ConfigError(f"--spot-check: {err}") from None
    if on_mismatch not in POLICIES:
        raise ConfigError(f"--on-mismatch: {on_mismatch!r} is not one of {', '.join(POLICIES)}")
    try:
        return DispatchOptions(spot_fraction=fraction, on_mismatch=on_mismatch,  # type: ignore[arg-type]
                               share_prewalks=share_prewalks, trial_jobs=trial_jobs)  # type: ignore[arg-type]
    except ValueError as err:
        raise ConfigError(f"--trial-jobs: {err}") from None


def _session_config(listen: list[str], connect: list[str], zenoh_config: str | None) -> zenoh.Config:
    """The master's zenoh config; ConfigError naming the bad endpoint or file instead of zenoh's error."""
    try:
        return master_config(listen, connect, zenoh_config)
    except zenoh.ZError as err:
        raise ConfigError(f"--listen/--connect/--zenoh-config: {zenoh_reason(err)}") from None
