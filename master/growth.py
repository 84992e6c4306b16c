"""A ladder that grows with the walk (issue 28): when the top deme is settled, the walk gets longer.

With `evolution.grow_to_middle_steps` set, a run starts on its configured walk (the paper's three
middle steps, 19 demes) and grows it by `grow_by_middle_steps` full steps at a time, with the demes
of the longer walk, until it has grow_to_middle_steps. The rule, a pure function of the store:

* **When.** At the start of a generation that has no evaluation yet, if in the generation before
  it at least grow_eligible_share x deme_size residents of the top deme reached that deme's
  threshold, as its deme statistics count them (a deme whose threshold the life cycle waived, with
  no resident at it, does not count). A settled top deme, not one lucky invader: in ladder-r6
  (runs/ladder-r6.dwa) deme 18 was first invaded in generation 383 and stayed thin, had 5 or more
  eligible residents first in generation 415 and 15 or more (half of 30) in 417, and then in 307
  of its 341 generations from 417 to 757; the rule would have grown its walk at generation 418.
  A run seeded into the top deme (`--seed-from walker`) grows as soon as its seeds meet the
  threshold under the run's own conditions (a friction range, say), and not before.
* **What.** The config's trajectory.n_middle_steps grows, evolution.n_demes follows the longer
  walk's ladder (common/deme_tests.py: 2 more steps of 0.6 s are 6 more partial demes) and the
  thresholds are derived again. The change is recorded like `--allow-config-change` (the store's
  config_changes, with a note saying why), so `demewalk config-history` lists every growth and
  export's config_at gives every generation the config it ran under.
* **Who moves.** No one: every individual keeps its position. Demes 0 to 9 keep their tests
  exactly (their tests end by 2.8 s, and the longer walk is the same motion until the shorter
  one's closing half step begins, at 2.8 s for three middle steps),
  the later ones now test more walk instead of the closing step, and the new demes at the top
  (the longer walk's whole task and its balance extensions) fill by migration from the old top,
  as every deme of the ladder was filled. Nothing is drawn, so a growth is deterministic, and a
  master that dies between a generation's commit and its growth grows at its restart: the rule
  reads the store only.
* **Then.** The transports carry the run's config digest, fixed for a master's life, so the engine
  stops at a growth (RunProgress.grown). `demewalk run` then opens the run again under the grown
  config, which the store now holds, and goes on by itself (master/run_cmd.run_local); for
  `demewalk master` (and a campaign's run) the same command resumes it. `demewalk run` and
  `demewalk campaign` resume on the stored config when no --config is given; --set values laid on
  it must not name the walk's length.

Why grow the walk rather than evolve on the paper's walk alone, or start on the long one: a
walker evolved on three middle steps does not walk far. The shipped walker survives 5 middle steps
in 60 % of conditions and 7 in 15 % (issue 28's table; docs/results.md has our held-out measure),
so a longer test is not met by chance and must be selected for; yet with a 31-step walk from the
start, the networks of the closing half step and the balance after it would be selected only by
the top demes, about 100 demes up, and would drift meanwhile. Growing by two steps keeps the whole
walk, its end and its balance, selected at the top at every stage, and each stage is a short step
(the walker, three steps strong, already walks five in most conditions).
"""

from __future__ import annotations

from collections.abc import Sequence

from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.deme_tests import deme_tests
from demewalk.master.store import ConfigChangeRecord, Store


def grown(cfg: RunConfig) -> RunConfig | None:
    """cfg one growth on: its walk grow_by_middle_steps longer (at most grow_to_middle_steps), its ladder
    to match; None when its walk does not grow (growth off, or already grown to its end)."""
    evo, n = cfg.evolution, cfg.trajectory.n_middle_steps
    if evo.grow_to_middle_steps <= n:
        return None
    longer = min(n + evo.grow_by_middle_steps, evo.grow_to_middle_steps)
    walk = cfg.trajectory.model_copy(update={"n_middle_steps": longer})
    n_demes = len(deme_tests(cfg.trial, walk.duration_s))
    return apply_overrides(cfg, [f"trajectory.n_middle_steps={longer}", f"evolution.n_demes={n_demes}"])


def top_settled(cfg: RunConfig, n_eligible: int, best: float | None, threshold: float) -> bool:
    """Whether the top deme's residents of one generation settle it: at least grow_eligible_share x
    deme_size of them reached its threshold (n_eligible), and its best did (score units), so that the
    count is not that of a deme whose threshold the life cycle waived because no deme reproduced."""
    need = cfg.evolution.grow_eligible_share * cfg.evolution.deme_size
    return best is not None and best >= threshold and n_eligible >= need - 1e-9


def growth_due(store: Store, run_id: int, cfg: RunConfig, thresholds: Sequence[float]) -> str | None:
    """Why the run's walk grows now (a note for the config change), or None if it does not.

    cfg must be the run's current config and thresholds its ladder's. Only at the start of a generation
    without evaluations, judged on the generation before it by its deme statistics, which the store
    keeps for every generation whatever its genome retention (the evaluations it may not keep).
    """
    after = grown(cfg)
    if after is None:
        return None
    run = store.run(run_id)
    g = run.generation
    if g == 0 or store.evaluations(run_id, g):
        return None
    top = cfg.evolution.n_demes - 1
    stat = next((d for d in store.deme_stats(run_id, g - 1) if d.deme == top), None)
    if stat is None or not top_settled(cfg, stat.n_eligible, stat.max, thresholds[top]):
        return None
    return (f"growth: {stat.n_eligible} of deme {top}'s {stat.occupancy} residents reached its threshold "
            f"{thresholds[top]:.2f} in generation {g - 1}, so the walk grows from {cfg.trajectory.n_middle_steps} "
            f"to {after.trajectory.n_middle_steps} middle steps ({cfg.evolution.n_demes} -> "
            f"{after.evolution.n_demes} demes)")


def grow_if_due(store: Store, run_id: int, cfg: RunConfig, thresholds: Sequence[float]) -> ConfigChangeRecord | None:
    """Record the run's growth if it is due (growth_due), returning the recorded change; else None."""
    note = growth_due(store, run_id, cfg, thresholds)
    if note is None:
        return None
    after = grown(cfg)
    assert after is not None
    return store.change_config(run_id, after, note=note)
