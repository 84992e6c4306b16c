"""A campaign file: several runs that one master serves at once, to one pool of workers (TOML).

    store = "runs/campaign"                  # directory: one SQLite file per run, <store>/<name>.db
    set = ["trial.n_trials=5"]               # optional: laid on every run's config, before its own set
    generations = 5000                       # optional: every run's default budget (life cycles in total)
    evaluations = 100000                     # optional: every run's default budget (evaluations in total)

    [[run]]
    name = "ladder-s20261218"                # the run's name (a key chunk: letters, digits, _ . : @ + = , -)
    seed = 20261218                          # its root seed (the config's `seed`)
    set = ["evolution.single_deme=true"]     # optional: --set overrides of this run
    evaluations = 50000                      # optional: its own budget (both kinds may be given)

Each run is what `demewalk master --db <store>/<name>.db --run <name> --set <campaign set>... --set
<run set>... --set seed=<seed>` would serve alone: the overrides are laid on the defaults for a new
run, on the stored config for one that exists (a change is refused unless --allow-config-change,
as for `master`). A budget is absolute, like --generations and --evaluations: a run ends at the
first generation boundary where it has done `generations` life cycles, or `evaluations`
evaluations, whichever comes first, so the same file resumes a stopped campaign.

Why one file per run: each run's file is exactly the file that run would have been served alone
from, so `archive`, `plot`, `report`, `progress`, `verify` and `master --db` work on it unchanged,
and the runs' threads never contend for one SQLite write lock.

Bad files are a ConfigError of one line (exit code 2): TOML syntax, unknown keys, a missing seed,
duplicate run names, a name that cannot be a key, a bad `set` (an unknown config key, a value out
of range, `seed` in a `set`), a run without any budget.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from demewalk.common.config import ConfigError, RunConfig, apply_overrides
from demewalk.common.keys import KeyExprError, check_run_id

#: The generations target of a run whose only budget is evaluations: no generation limit in practice.
NO_GENERATION_LIMIT = 2**62


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


def _check_sets(items: tuple[str, ...]) -> tuple[str, ...]:
    for item in items:
        key = item.partition("=")[0].strip()
        if "=" not in item:
            raise ValueError(f"{item!r} is not of the form key=value")
        if key == "seed":
            raise ValueError("give the root seed as the run's `seed`, not in `set`")
    return items


class RunSpec(_Frozen):
    """One run of a campaign: its name, root seed, --set overrides, and budget (absolute targets)."""

    name: str = Field(strict=True)
    seed: int = Field(ge=0, lt=2**63, strict=True)
    set: tuple[str, ...] = ()
    generations: int | None = Field(default=None, ge=0, strict=True)  # life cycles in total
    evaluations: int | None = Field(default=None, ge=0, strict=True)  # evaluations in total

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        try:
            return check_run_id(v)
        except KeyExprError as err:
            raise ValueError(str(err)) from None

    @field_validator("set")
    @classmethod
    def _sets(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        return _check_sets(v)


class CampaignSpec(_Frozen):
    """A campaign file's contents: where the stores are, what every run shares, and the runs."""

    store: str | None = None  # directory of the runs' files, relative to the current directory
    set: tuple[str, ...] = ()  # laid on every run's config, before the run's own
    generations: int | None = Field(default=None, ge=0, strict=True)
    evaluations: int | None = Field(default=None, ge=0, strict=True)
    runs: tuple[RunSpec, ...] = Field(alias="run", min_length=1)

    @field_validator("set")
    @classmethod
    def _sets(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        return _check_sets(v)

    @model_validator(mode="after")
    def _unique_and_budgeted(self) -> CampaignSpec:
        seen: set[str] = set()
        for r in self.runs:
            if r.name in seen:
                raise ValueError(f"run name {r.name!r} is given twice")
            seen.add(r.name)
            if self.budget(r) == (NO_GENERATION_LIMIT, None):
                raise ValueError(f"run {r.name!r} has no budget: give `generations` and/or `evaluations`, "
                                 "for it or for the whole campaign")
        return self

    def budget(self, run: RunSpec) -> tuple[int, int | None]:
        """(generations, evaluations) targets of a run: its own, else the campaign's; no generation
        target is NO_GENERATION_LIMIT, no evaluation target None."""
        gens = run.generations if run.generations is not None else self.generations
        evals = run.evaluations if run.evaluations is not None else self.evaluations
        return (NO_GENERATION_LIMIT if gens is None else gens), evals

    def overrides(self, run: RunSpec) -> tuple[str, ...]:
        """The --set overrides that make a run's config: the campaign's, the run's, then its seed."""
        return (*self.set, *run.set, f"seed={run.seed}")

    def db(self, run: RunSpec, store: Path) -> Path:
        """The run's SQLite file in the store directory."""
        return store / f"{run.name}.db"


def _one_line(err: ValidationError) -> str:
    """A pydantic error as one line: each problem as `where: what`, joined by `; `."""
    parts = []
    for e in err.errors():
        where = "".join(f"[{x}]" if isinstance(x, int) else f".{x}" for x in e["loc"]).lstrip(".")
        msg = "unknown key" if e["type"] == "extra_forbidden" else e["msg"].removeprefix("Value error, ")
        parts.append(f"{where}: {msg}" if where else msg)
    return "; ".join(parts)


def load_campaign(path: str | Path) -> CampaignSpec:
    """Read and check a campaign file; ConfigError of one line for anything wrong with it,
    including a `set` that does not make a valid config (checked on the defaults)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"campaign file {str(p)!r} does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"campaign file {str(p)!r} is not valid TOML: {err}") from None
    try:
        spec = CampaignSpec.model_validate(data)
    except ValidationError as err:
        raise ConfigError(f"campaign file {str(p)!r}: {_one_line(err)}") from None
    for r in spec.runs:
        try:
            apply_overrides(RunConfig(), list(spec.overrides(r)))
        except ConfigError as err:
            raise ConfigError(f"campaign file {str(p)!r}, run {r.name!r}: {' '.join(str(err).split())}") from None
    return spec
