"""A run's config history: what each config change changed, and supplying an old config the store lost.

A run resumed with `--allow-config-change` runs under a new config from its current generation
on; the store records the change (config_changes) with the digests and the configs before and
after, and master/export's config_at gives every generation its own. Stores of schema 2 and before
kept only the old config's digest, so the generations before a run's first change had no config;
`supply` puts it back from a file, and the digest proves it is that config: a config is its
canonical JSON, and the digest is that JSON's SHA-256.

The command line is master/viz_cli's config-history.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from demewalk.common.config import ConfigError, RunConfig, load_config
from demewalk.master.export import FORMAT, read_controller
from demewalk.master.store import ConfigChangeRecord, RunRecord, Store


@dataclass(frozen=True, slots=True)
class FieldChange:
    """One config field a change changed: its dotted name, and its value before and after (JSON values)."""

    name: str
    old: Any
    new: Any


def changed_fields(old: RunConfig, new: RunConfig) -> list[FieldChange]:
    """The fields whose values differ between two configs, by dotted name."""
    a, b = _flat(old.model_dump(mode="json")), _flat(new.model_dump(mode="json"))
    return [FieldChange(k, a.get(k), b.get(k)) for k in sorted(a.keys() | b.keys()) if a.get(k) != b.get(k)]


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


@dataclass(frozen=True, slots=True)
class Change:
    """A recorded config change, and what it changed (None: its old config is not in the store)."""

    record: ConfigChangeRecord
    fields: tuple[FieldChange, ...] | None


def changes(store: Store, run: RunRecord) -> list[Change]:
    """The run's config changes, oldest first, with the fields each changed where both configs are known."""
    out = []
    for c in store.config_changes(run.id):
        old = c.old_config()
        out.append(Change(c, None if old is None else tuple(changed_fields(old, c.config()))))
    return out


def describe(run: RunRecord, found: list[Change]) -> list[str]:
    """Lines for a person: the run's current config, then each change with the fields it changed."""
    lines = [f"run {run.name!r} (generation {run.generation}): config {run.config_digest[:12]}, "
             f"{len(found)} config change(s)"]
    for ch in found:
        c = ch.record
        lines.append(f"  generation {c.generation}: {c.old_digest[:12]} -> {c.new_digest[:12]}"
                     + (f" ({c.note})" if c.note else ""))
        if ch.fields is None:
            lines.append(f"    the old config {c.old_digest[:12]} is not in the store, so what changed is unknown; "
                         "supply it with --supply FILE")
        elif not ch.fields:
            lines.append("    no field differs")
        for f in ch.fields or ():
            lines.append(f"    {f.name}: {json.dumps(f.old)} -> {json.dumps(f.new)}")
    return lines


def read_config_file(path: str | Path) -> RunConfig:
    """The config in a file: a run config (JSON, as `demewalk config` prints it) or a controller file (export)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config file {str(p)!r} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"config file {str(p)!r} is not valid JSON: {err}") from None
    if isinstance(data, dict) and data.get("format") == FORMAT:
        return read_controller(p).config
    return load_config(p)


def supply(store: Store, path: str | Path, run: RunRecord | None = None) -> tuple[RunConfig, list[ConfigChangeRecord]]:
    """Fill in the file's config as the lost old config of the changes (of run, or any run) that left it.

    Returns the config and the changes filled (none: they hold it already); a config no change
    left is refused (StoreError) and nothing is written.
    """
    cfg = read_config_file(path)
    return cfg, list(store.supply_old_config(cfg, None if run is None else run.id))
