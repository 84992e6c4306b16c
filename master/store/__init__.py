"""The master's SQLite store: everything a run is, behind one class that returns frozen records.

SQLAlchemy 2.0 typed models over one SQLite file in WAL mode. Every row is keyed by run id, so
several runs can share a file. Reads return plain frozen dataclasses, never ORM rows; each write
is one transaction (`with Session.begin()`), and a generation's life cycle is written in one.

Tables: demewalk_meta (schema version), runs, config_changes, generations, individuals, genomes,
evaluations, deme_stats, migrations, invasions. A failed evaluation's score is stored as NULL (and
read as None); SQLite cannot hold NaN. Genomes are raw little-endian float32, the wire format, in
their own table.

The package, from the ground up (callers import from `master.store` alone):

    schema.py      the tables (ORM rows), SCHEMA_VERSION, StoreError, genome_bytes
    records.py     the frozen records reads return, and the conversions from rows
    migrations.py  upgrades of older schema versions (1: genome in the individuals row; 2: no old config)
    file.py        StoreFile: the file opened (once per process, WAL), transactions, errors, integrity
    reads.py       StoreReads(StoreFile): every read
    writes.py      Store(StoreReads): the writes (runs, config changes, evaluations, life cycles)
"""

from demewalk.master.store.records import (
    ConfigChangeRecord,
    DemeStatRecord,
    EvaluationRecord,
    GenerationRecord,
    IndividualRecord,
    InvasionRecord,
    MigrationRecord,
    RunRecord,
    TrialRecord,
)
from demewalk.master.store.schema import (
    SCHEMA_VERSION,
    Base,
    ConfigChangeRow,
    DemeStatRow,
    EvaluationRow,
    GenerationRow,
    GenomeRow,
    IndividualRow,
    InvasionRow,
    MetaRow,
    MigrationRow,
    RunRow,
    StoreError,
    genome_bytes,
)
from demewalk.master.store.writes import RETENTIONS, Store

__all__ = [
    "RETENTIONS",
    "SCHEMA_VERSION",
    "Base",
    "ConfigChangeRecord",
    "ConfigChangeRow",
    "DemeStatRecord",
    "DemeStatRow",
    "EvaluationRecord",
    "EvaluationRow",
    "GenerationRecord",
    "GenerationRow",
    "GenomeRow",
    "IndividualRecord",
    "IndividualRow",
    "InvasionRecord",
    "InvasionRow",
    "MetaRow",
    "MigrationRecord",
    "MigrationRow",
    "RunRecord",
    "RunRow",
    "Store",
    "StoreError",
    "TrialRecord",
    "genome_bytes",
]
