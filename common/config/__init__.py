"""The run's whole config: one frozen pydantic model composed of sections, with a stable digest.

A config is loaded from JSON (or built from defaults), optionally changed by `key.sub=value`
overrides, validated, and identified by the SHA-256 of its canonical JSON form.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError, model_validator

from demewalk.common.config.base import Section
from demewalk.common.config.controller import NetworkConfig, TrajectoryConfig
from demewalk.common.config.evaluation import ScoreConfig, TrialConfig
from demewalk.common.config.evolution import EvolutionConfig
from demewalk.common.config.pneumatics import PneumaticConfig
from demewalk.common.config.world import WorldConfig
from demewalk.common.deme_tests import deme_tests
from demewalk.common.errors import CliError

__all__ = [
    "ConfigError",
    "EvolutionConfig",
    "NetworkConfig",
    "PneumaticConfig",
    "RunConfig",
    "ScoreConfig",
    "TrajectoryConfig",
    "TrialConfig",
    "WorldConfig",
    "apply_overrides",
    "changed_fields",
    "describe_changes",
    "load_config",
]


#: (section, field) -> the value that reproduces runs stored before the field existed. Such a field
#: is left out of the canonical JSON at that value, and filled in with it when a stored config
#: lacks it. Append only: stored digests depend on it.
LEGACY_VALUES: dict[tuple[str, str], Any] = {
    ("evolution", "condition_pool_size"): 0,
    ("world", "foot_spinning_friction_m"): 0.0,
    ("trial", "friction_min"): None,
    ("trial", "friction_max"): None,
    ("trial", "payload_kg_min"): 0.0,
    ("trial", "payload_kg_max"): 0.0,
    ("trial", "latency_s_min"): 0.0,
    ("trial", "latency_s_max"): 0.0,
    ("evolution", "grow_to_middle_steps"): 0,
    ("evolution", "grow_by_middle_steps"): 2,
    ("evolution", "grow_eligible_share"): 0.5,
}


class ConfigError(CliError, ValueError):
    """A config that fails validation; the message names each bad field."""


class RunConfig(Section):
    """Everything that defines a run, apart from its database."""

    seed: int = Field(default=20070214, ge=0, lt=2**63)
    world: WorldConfig = WorldConfig()
    pneumatics: PneumaticConfig = PneumaticConfig()
    trajectory: TrajectoryConfig = TrajectoryConfig()
    network: NetworkConfig = NetworkConfig()
    trial: TrialConfig = TrialConfig()
    score: ScoreConfig = ScoreConfig()
    evolution: EvolutionConfig = EvolutionConfig()

    @model_validator(mode="after")
    def _ladder_fits(self) -> RunConfig:
        # The ladder of deme tests is derived from the walk; the evolution must have as many demes.
        n = len(deme_tests(self.trial, self.trajectory.duration_s))
        if self.evolution.n_demes != n:
            raise ValueError(
                f"evolution.n_demes={self.evolution.n_demes} but the walk and trial config give a ladder "
                f"of {n} deme tests; set evolution.n_demes={n}"
            )
        return self

    @model_validator(mode="after")
    def _growth_fits(self) -> RunConfig:
        # A growing walk re-derives its ladder and thresholds at each growth (master/growth.py).
        evo, n = self.evolution, self.trajectory.n_middle_steps
        if evo.grow_to_middle_steps == 0:
            return self
        if evo.grow_to_middle_steps % 2 != 1 or evo.grow_to_middle_steps < n:
            raise ValueError(f"evolution.grow_to_middle_steps={evo.grow_to_middle_steps} must be odd and at least "
                             f"trajectory.n_middle_steps={n} (0: the walk never grows)")
        if evo.thresholds is not None or evo.single_deme:
            raise ValueError("a growing walk (evolution.grow_to_middle_steps) needs derived thresholds "
                             "(evolution.thresholds=null) and the ladder (evolution.single_deme=false)")
        return self

    @model_validator(mode="after")
    def _pool_holds_a_job(self) -> RunConfig:
        pool, n = self.evolution.condition_pool_size, self.trial.n_trials
        if 0 < pool < n:
            raise ValueError(
                f"evolution.condition_pool_size={pool} is smaller than trial.n_trials={n}: a job draws "
                f"its trials distinct from the pool"
            )
        return self

    @model_validator(mode="after")
    def _floor_settable(self) -> RunConfig:
        # The combined friction is set through the ground's (mu / foot friction): a frictionless
        # foot leaves nothing to set it with.
        if self.trial.draws_floor and self.world.foot_friction <= 0.0:
            raise ValueError("trial.friction_min/max set the floor friction through world.foot_friction, "
                             "which is 0")
        return self

    def canonical_json(self) -> str:
        """The config as sorted, compact JSON: the form that is stored and digested.

        Fields added after runs were stored are left out while they hold the value that reproduces
        the code before them (LEGACY_VALUES), so a stored run keeps its digest.
        """
        data = self.model_dump(mode="json")
        for (section, name), value in LEGACY_VALUES.items():
            if data[section][name] == value:
                del data[section][name]
        return json.dumps(data, sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_stored(cls, stored: str | dict[str, Any], source: str = "stored config") -> RunConfig:
        """The config of a canonical (complete) form read back from a store, an archive or the wire.

        A field missing there predates it and takes its legacy value, not today's default.
        """
        data = json.loads(stored) if isinstance(stored, str) else json.loads(json.dumps(stored))
        if not isinstance(data, dict):
            raise ConfigError(f"invalid config ({source}): not a JSON object")
        for (section, name), value in LEGACY_VALUES.items():
            part = data.get(section)
            if isinstance(part, dict) and name not in part:
                part[name] = value
        return validate_config(data, source)

    def digest(self) -> str:
        """SHA-256 hex digest of the canonical JSON: the config's identity on the wire."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()


def changed_fields(old: RunConfig, new: RunConfig) -> list[tuple[str, Any, Any]]:
    """The fields whose value differs between two configs: (dotted key, old value, new value), by key.

    Values are in their JSON form; a list (thresholds) is one field. Empty exactly when the digests agree.
    """
    out: list[tuple[str, Any, Any]] = []

    def walk(a: Any, b: Any, key: str) -> None:
        if isinstance(a, dict) and isinstance(b, dict):
            for k in sorted(a.keys() | b.keys()):
                walk(a.get(k), b.get(k), f"{key}.{k}" if key else k)
        elif a != b:
            out.append((key, a, b))

    walk(old.model_dump(mode="json"), new.model_dump(mode="json"), "")
    return out


def describe_changes(old: RunConfig, new: RunConfig, limit: int = 8) -> str:
    """The changed fields on one line, "evolution.threshold_fraction: 0.8 -> 0.7; ...", at most
    `limit` of them and then how many more (a whole other config can differ in dozens)."""
    fields = changed_fields(old, new)
    parts = [f"{k}: {json.dumps(a)} -> {json.dumps(b)}" for k, a, b in fields[:limit]]
    if len(fields) > limit:
        parts.append(f"and {len(fields) - limit} more")
    return "; ".join(parts) or "no field"


def _explain(err: ValidationError, source: str) -> ConfigError:
    # One line, naming every bad field: bad input gets one clear line.
    parts = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        parts.append(f"{loc}: {e['msg']}")
    return ConfigError(f"invalid config ({source}): " + "; ".join(parts))


def validate_config(data: dict[str, Any], source: str = "config") -> RunConfig:
    """Build a RunConfig from plain data, raising ConfigError that names every bad field."""
    try:
        return RunConfig.model_validate(data)
    except ValidationError as err:
        raise _explain(err, source) from None


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_overrides(cfg: RunConfig, overrides: list[str]) -> RunConfig:
    """Apply `a.b.c=value` overrides (value parsed as JSON, else a string) to a config."""
    data = cfg.model_dump(mode="json")
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value")
        key, _, raw = item.partition("=")
        parts = key.strip().split(".")
        node: Any = data
        for i, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                where = ".".join(parts[:i]) or "the config"
                known = ", ".join(sorted(node)) if isinstance(node, dict) else "none"
                raise ConfigError(f"unknown config key {key!r}: {where} has no {part!r} (keys: {known})")
            if i == len(parts) - 1:
                node[part] = _parse_value(raw)
            else:
                node = node[part]
    keys = {item.partition("=")[0].strip() for item in overrides}
    if "world.urdf_path" in keys and "world.urdf_sha256" not in keys:
        data["world"]["urdf_sha256"] = ""  # another robot file: hash the new one
    return validate_config(data, "after --set overrides")


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> RunConfig:
    """Load a JSON config file (or the defaults when path is None) and apply overrides."""
    if path is None:
        cfg = RunConfig()
    else:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {str(p)!r} does not exist")
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as err:
            raise ConfigError(f"config file {str(p)!r} is not valid JSON: {err}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {str(p)!r} must hold a JSON object")
        cfg = validate_config(data, str(p))
    return apply_overrides(cfg, overrides or []) if overrides else cfg
