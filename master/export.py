"""Which stored controller to show, and the controller file: export and import.

Picking: a run in a store (by name; without one, the file's only run), then the best individual of a deme whose
genome is still stored, at a given generation or the latest one with such a best. Every failure
is a VizError whose message names what exists instead.

The controller file (JSON, UTF-8) holds one individual and everything needed to evaluate it again:

    {
      "format": "demewalk.controller",          # FORMAT
      "version": 1,                             # VERSION; readers refuse other versions
      "config_digest": "<sha256 hex>",          # RunConfig.digest() of "config"
      "config": {...},                          # the run's full RunConfig as JSON
      "schedule": {"slice_s": 0.1, "crossfade_s": 0.05, "walk_duration_s": 3.4,
                   "slices": [[chromosome, topology], ...]},   # one per 100 ms slice
      "networks": [                             # one per chromosome, in genome order
        {"chromosome": 0, "topology": "step_off", "n_weights": 73, "weights": [...]}, ...],
      "genome": {"dtype": "float32", "n_weights": 2452, "sha256": "<of the raw little-endian bytes>"},
      "balancer": {"topology": "balance", "n_weights": 33, "weights": [...]},
      "provenance": {"run": "main", "run_id": 1, "generation": 120, "deme": 5, "individual_id": 4711,
                     "score": 31.2, "trial_seeds": [...], "exported_at": "<ISO 8601 UTC>",
                     "demewalk_version": "0.1.0"}
    }

Weights are the float32 values written as JSON numbers (exact: every float32 is a float64). The
layout of a network's weights is common.networks'. "balancer" is the pre-evolved balance network
this demewalk loaded at export time (the store does not keep it): evaluating the file elsewhere
reproduces the stored score only with the same balancer, and load_controller warns if it differs.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from demewalk.common.config import ConfigError, RunConfig
from demewalk.common.errors import CliError
from demewalk.common.genome import GenomeLayout
from demewalk.common.networks import TOPO_BALANCE, make_topologies
from demewalk.common.resources import named_controller
from demewalk.common.schedule import Schedule
from demewalk.master.store import EvaluationRecord, IndividualRecord, RunRecord, Store, StoreError
from demewalk.worker import simulate

FORMAT: Final = "demewalk.controller"
VERSION: Final = 1

Genome = npt.NDArray[np.float32]


class VizError(CliError, ValueError):
    """What was asked to be shown or exported is not in the store; the message says what is."""


class UnknownConfigError(VizError):
    """A generation's config is one the store no longer holds (only its digest); it can be supplied."""


class ControllerFileError(VizError, ConfigError):
    """A controller file of the wrong format, version or shape (a ConfigError too, for the CLI)."""


class BalancerMismatchWarning(UserWarning):
    """The file's balancer differs from the one this demewalk loads, so scores may differ."""


# --------------------------------------------------------------------------------------------
# Picking a run and a deme's best


def open_store(db: str | Path) -> Store:
    """The store in an existing file; a missing or foreign file is a VizError."""
    try:
        return Store(db, create=False)
    except StoreError as err:
        raise VizError(str(err)) from None


def pick_run(store: Store, name: str | None) -> RunRecord:
    """The run called name; without a name, the file's only run.

    A file of several runs and no name is refused, naming them (Store.only_run, the rule every
    command shares).
    """
    if name is None:
        only = store.only_run("name the one meant with --run NAME")
        if only is not None:
            return only
    runs = store.runs()
    if not runs:
        raise VizError(f"{str(store.path)!r} holds no runs yet; start one with demewalk run --db {store.path}")
    for r in runs:
        if r.name == name:
            return r
    raise VizError(f"no run named {name!r} in {str(store.path)!r}; runs: {', '.join(r.name for r in runs)}")


def number_ranges(values: list[int]) -> str:
    """Whole numbers as runs: 1, 2, 3, 7 -> "1-3, 7"."""
    out: list[str] = []
    for v in sorted(set(values)):
        if out and v == int(out[-1].split("-")[-1]) + 1:
            out[-1] = f"{out[-1].split('-')[0]}-{v}"
        else:
            out.append(str(v))
    return ", ".join(out)


def demes_with_best(store: Store, run: RunRecord) -> list[int]:
    """Demes that have an evaluated individual with its genome still stored."""
    return [d for d in range(run.config().evolution.n_demes) if store.best(run.id, d) is not None]


def config_at(store: Store, run: RunRecord, generation: int) -> RunConfig:
    """The config a generation was evaluated under (a run's config may change from some generation on).

    Before the first change: that change's old config; from a change on: its new config. Each is
    checked against the digest the change recorded. An old config the store lost (schema 2 and
    before kept only its digest) is an UnknownConfigError that says how to supply it.
    """
    changes = store.config_changes(run.id)
    applied = [c for c in changes if c.generation <= generation]
    if applied:
        return _checked(run, applied[-1].config_json, applied[-1].new_digest)
    if not changes:
        return run.config()
    first = changes[0]
    if first.old_config_json is None:
        raise UnknownConfigError(
            f"generation {generation} of run {run.name!r} was evaluated under config {first.old_digest[:12]}, "
            f"which the store lost when it was changed at generation {first.generation} (before store schema 3 "
            f"only its digest was kept); write it to a file (demewalk config [--set KEY=VALUE]... > old.json) "
            f"and give it with demewalk config-history {store.path} --run {run.name} --supply old.json"
        )
    return _checked(run, first.old_config_json, first.old_digest)


def _checked(run: RunRecord, stored: str, digest: str) -> RunConfig:
    cfg = RunConfig.from_stored(stored)
    if cfg.digest() != digest:
        raise VizError(f"run {run.name!r} stores config {digest[:12]}, which this demewalk reads as "
                       f"{cfg.digest()[:12]} (a config field changed meaning); use the demewalk that wrote it")
    return cfg


@dataclass(frozen=True, slots=True)
class Best:
    """A deme's best individual at one generation, with its evaluation, genome and config."""

    run: RunRecord
    config: RunConfig
    individual: IndividualRecord
    evaluation: EvaluationRecord
    genome: Genome

    @property
    def label(self) -> str:
        """Row label: deme, generation, score."""
        e = self.evaluation
        return f"deme {e.deme}, generation {e.generation}, score {_score(e.score)}"

    @property
    def first_seed(self) -> int:
        return self.evaluation.trials[0].seed


def _score(x: float | None) -> str:
    return "failed" if x is None else f"{x:.2f}"


def pick_best(store: Store, run: RunRecord, deme: int, generation: int | None = None) -> Best:
    """The best individual of deme (highest score, then lowest id) whose genome is stored."""
    cfg = run.config()
    n = cfg.evolution.n_demes
    if not 0 <= deme < n:
        raise VizError(f"deme {deme} is outside the ladder 0..{n - 1} of run {run.name!r}")
    pair: tuple[IndividualRecord, EvaluationRecord] | None
    if generation is None:
        pair = store.best(run.id, deme)
        if pair is None:
            have = demes_with_best(store, run)
            where = f"demes with a best: {number_ranges(have)}" if have else (
                f"no deme has one yet (run {run.name!r} is at generation {run.generation})")
            raise VizError(f"deme {deme} has no stored best; {where}")
    else:
        pair = _best_at(store, run, deme, generation)
        if pair is None:
            gens = [s.generation for s in store.deme_stats(run.id) if s.deme == deme and s.best_individual is not None]
            where = (f"generations with a best of deme {deme}: {number_ranges(gens)}" if gens
                     else f"deme {deme} has none in any completed generation")
            raise VizError(f"deme {deme} has no stored best in generation {generation}; {where}")
    ind, ev = pair
    assert ind.genome is not None  # both queries require a stored genome
    cfg = config_at(store, run, ev.generation)
    genome = GenomeLayout.from_config(cfg.trajectory, cfg.network).from_bytes(ind.genome)
    return Best(run, cfg, ind, ev, genome)


def _best_at(
    store: Store, run: RunRecord, deme: int, generation: int
) -> tuple[IndividualRecord, EvaluationRecord] | None:
    evals = [e for e in store.evaluations(run.id, generation) if e.deme == deme and e.score is not None]
    evals.sort(key=lambda e: (-(e.score or 0.0), e.individual_id))
    for e in evals:
        ind = store.individual(run.id, e.individual_id)
        if ind.genome is not None:
            return ind, e
    return None


# --------------------------------------------------------------------------------------------
# The file


def _version() -> str:
    try:
        return metadata.version("demewalk")
    except metadata.PackageNotFoundError:
        return "unknown"


def _floats(a: npt.ArrayLike) -> list[float]:
    return [float(v) for v in np.asarray(a).ravel()]


def controller_document(best: Best, balancer: npt.ArrayLike) -> dict[str, Any]:
    """The controller file's content for one picked individual and the balancer it ran with."""
    cfg = best.config
    schedule = Schedule(cfg.trajectory)
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    g = layout.check(best.genome)
    e = best.evaluation
    return {
        "format": FORMAT,
        "version": VERSION,
        "config_digest": cfg.digest(),
        "config": cfg.model_dump(mode="json"),
        "schedule": {
            "slice_s": schedule.slice_s, "crossfade_s": schedule.crossfade_s,
            "walk_duration_s": schedule.walk_duration_s,
            "slices": [[s.chromosome, s.topology] for s in schedule.slices],
        },
        "networks": [
            {"chromosome": i, "topology": layout.chromosome_topology[i], "n_weights": layout.sizes[i],
             "weights": _floats(layout.chromosome(g, i))}
            for i in range(layout.n_chromosomes)
        ],
        "genome": {"dtype": "float32", "n_weights": layout.n_weights,
                   "sha256": hashlib.sha256(layout.to_bytes(g)).hexdigest()},
        "balancer": {"topology": TOPO_BALANCE, "n_weights": int(np.size(balancer)), "weights": _floats(balancer)},
        "provenance": {
            "run": best.run.name, "run_id": best.run.id, "generation": e.generation, "deme": e.deme,
            "individual_id": best.individual.id, "score": e.score,
            "trial_seeds": [t.seed for t in e.trials],
            "exported_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "demewalk_version": _version(),
        },
    }


def export_controller(
    best: Best, path: str | Path, balancer: npt.ArrayLike | None = None, provenance: dict[str, Any] | None = None
) -> Path:
    """Write best's controller file; the balancer defaults to the one this demewalk loads.

    provenance: more facts of where the individual came from (say, the run's archive), added to the file's.
    """
    if balancer is None:
        balancer = simulate.load_balancer(best.config)
    doc = controller_document(best, balancer)
    doc["provenance"].update(provenance or {})
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(doc, indent=1) + "\n")
    return p


@dataclass(frozen=True, slots=True)
class ControllerFile:
    """A controller file, checked: its config, genome, balancer and provenance."""

    config: RunConfig
    genome: Genome
    balancer: npt.NDArray[np.float64]
    provenance: dict[str, Any]


#: The name that stands for the shipped walker (common/data/walker.json) wherever a command asks for
#: a controller file.
WALKER_NAME = "walker"


def controller_path(name: str | Path) -> Path:
    """The controller file a command-line name means: 'walker' is the shipped walker, 'walker-robust' the
    robust one (common/resources.CONTROLLER_NAMES; a ControllerFileError while it is not shipped), anything
    else a path."""
    try:
        named = named_controller(str(name))
    except FileNotFoundError as err:
        raise ControllerFileError(str(err)) from None
    return Path(name) if named is None else named


def read_controller(path: str | Path) -> ControllerFile:
    """Read and check a controller file; any mismatch is a ControllerFileError saying what."""
    p = Path(path)
    where = repr(str(p))
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ControllerFileError(f"controller file {where} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ControllerFileError(f"{where} is not a {FORMAT} file (not JSON: {err})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ControllerFileError(f"{where} is not a {FORMAT} file (format {got!r})")
    if doc.get("version") != VERSION:
        raise ControllerFileError(f"{where} is {FORMAT} version {doc.get('version')!r}; "
                                  f"this demewalk reads version {VERSION}")
    try:
        cfg = RunConfig.from_stored(doc["config"], f"{p} config")
        networks, schedule_doc = doc["networks"], doc["schedule"]
        genome_doc, balancer_doc = doc["genome"], doc["balancer"]
        provenance = dict(doc.get("provenance") or {})
    except ConfigError as err:
        raise ControllerFileError(str(err)) from None
    except (KeyError, TypeError) as err:
        raise ControllerFileError(f"{where} lacks the field {err}") from None
    if cfg.digest() != doc.get("config_digest"):
        raise ControllerFileError(
            f"{where}: its config has digest {cfg.digest()[:12]} here, but the file says "
            f"{str(doc.get('config_digest'))[:12]} (written by another demewalk version, or edited)")
    genome = _genome_from(where, cfg, networks, schedule_doc, genome_doc)
    balancer = _balancer_from(where, cfg, balancer_doc)
    return ControllerFile(cfg, genome, balancer, provenance)


def _genome_from(where: str, cfg: RunConfig, networks: Any, schedule_doc: Any, genome_doc: Any) -> Genome:
    layout = GenomeLayout.from_config(cfg.trajectory, cfg.network)
    slices = [list(s) for s in Schedule(cfg.trajectory).slices]
    if not isinstance(schedule_doc, dict) or schedule_doc.get("slices") != slices:
        raise ControllerFileError(f"{where}: its schedule does not match the one its config gives")
    if not isinstance(networks, list) or len(networks) != layout.n_chromosomes:
        got = len(networks) if isinstance(networks, list) else type(networks).__name__
        raise ControllerFileError(f"{where}: {got} networks, expected {layout.n_chromosomes}")
    parts = []
    for i, net in enumerate(networks):
        want = (i, layout.chromosome_topology[i], layout.sizes[i])
        got = (net.get("chromosome"), net.get("topology"), net.get("n_weights")) if isinstance(net, dict) else None
        w = net.get("weights") if isinstance(net, dict) else None
        if got != want or not isinstance(w, list) or len(w) != layout.sizes[i]:
            raise ControllerFileError(
                f"{where}: network {i} should be chromosome {i}, a {want[1]} network of {want[2]} weights; "
                f"the file has {got} with {len(w) if isinstance(w, list) else 'no'} weights")
        parts.append(w)
    try:
        flat = np.array([v for w in parts for v in w], dtype=np.float64)
    except (TypeError, ValueError):
        raise ControllerFileError(f"{where}: weights are not all numbers") from None
    if not np.all(np.isfinite(flat)) or not np.array_equal(flat.astype(np.float32).astype(np.float64), flat):
        raise ControllerFileError(f"{where}: weights are not all finite float32 values")
    genome = layout.check(flat.astype(np.float32))
    digest = hashlib.sha256(layout.to_bytes(genome)).hexdigest()
    if not isinstance(genome_doc, dict) or genome_doc.get("sha256") != digest:
        raise ControllerFileError(f"{where}: the weights do not match the genome checksum (edited or damaged)")
    return genome


def _balancer_from(where: str, cfg: RunConfig, balancer_doc: Any) -> npt.NDArray[np.float64]:
    n = make_topologies(cfg.network)[TOPO_BALANCE].n_weights
    w = balancer_doc.get("weights") if isinstance(balancer_doc, dict) else None
    if not isinstance(w, list) or len(w) != n:
        raise ControllerFileError(f"{where}: the balancer should have {n} weights")
    return np.array(w, dtype=np.float64)


def load_controller(path: str | Path) -> tuple[RunConfig, Genome]:
    """The config and float32 genome of a controller file, for `demewalk evaluate --genome FILE`.

    Warns (BalancerMismatchWarning) if the file's balancer is not the one this demewalk loads.
    """
    ctrl = read_controller(path)
    here = simulate.load_balancer(ctrl.config)
    if here.shape != ctrl.balancer.shape or not np.array_equal(here, ctrl.balancer):
        warnings.warn(f"{str(path)!r} was exported with another balance network than this demewalk's; "
                      "its scores may not reproduce", BalancerMismatchWarning, stacklevel=2)
    return ctrl.config, ctrl.genome
