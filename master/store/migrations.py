"""Schema upgrades: each older version of a store file brought to SCHEMA_VERSION in one transaction.

Version 1 kept the genome in the individuals row; version 2 keeps it in the genomes table.
Version 2 recorded of a config change only the old config's digest; version 3 keeps the old
config too (config_changes.old_config_json). Opening an older file upgrades it step by step in
one transaction (a failure leaves it as it was), then VACUUMs it. A file that another process (an
older demewalk still running) has open is left alone, with an error.
"""

from __future__ import annotations

import os
import sqlite3
import struct
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Final

from sqlalchemy.dialects import sqlite as sqlite_dialect
from sqlalchemy.schema import CreateTable

from demewalk.master.store.schema import SCHEMA_VERSION, Base, GenomeRow, StoreError


def _v1_to_v2(con: sqlite3.Connection) -> None:
    """Move version 1's genome column into the genomes table (inside the caller's transaction)."""
    table = Base.metadata.tables[GenomeRow.__tablename__]  # the DDL create_all emits, so both agree
    con.execute(str(CreateTable(table).compile(dialect=sqlite_dialect.dialect())))
    con.execute(
        "INSERT INTO genomes (run_id, individual_id, genome) "
        "SELECT run_id, id, genome FROM individuals WHERE genome IS NOT NULL"
    )
    con.execute("ALTER TABLE individuals DROP COLUMN genome")


def _v2_to_v3(con: sqlite3.Connection) -> None:
    """Add config_changes.old_config_json, filled where the run's previous change gives it.

    A change's old config is the config of the run's change before it when that one's new digest is
    this one's old digest; a first change's old config was lost (NULL), to be supplied later.
    """
    con.execute("ALTER TABLE config_changes ADD COLUMN old_config_json TEXT")
    rows = con.execute(
        "SELECT id, run_id, old_digest, new_digest, config_json FROM config_changes ORDER BY run_id, id"
    ).fetchall()
    for (cid, run_id, old_digest, _new, _cfg), prev in zip(rows[1:], rows[:-1], strict=True):
        if prev[1] == run_id and prev[3] == old_digest:
            con.execute("UPDATE config_changes SET old_config_json = ? WHERE id = ?", (prev[4], cid))


#: The step from each older schema version to the next; upgrade() takes them in turn.
UPGRADES: Final[dict[int, Callable[[sqlite3.Connection], None]]] = {1: _v1_to_v2, 2: _v2_to_v3}

_SHM_DMS_BYTE: Final = 128  # SQLite's unix VFS: each connection in WAL mode read-locks this byte of -shm


def _other_process_on(path: Path) -> int | None:
    """The pid of another process with this WAL-mode SQLite file open, if any (Linux; else None)."""
    shm = path.with_name(path.name + "-shm")
    if sys.platform != "linux" or not shm.exists():
        return None
    import fcntl  # POSIX only

    fd = os.open(shm, os.O_RDONLY)
    try:
        query = struct.pack("hhqqi4x", fcntl.F_WRLCK, os.SEEK_SET, _SHM_DMS_BYTE, 1, 0)
        kind, _whence, _start, _len, pid = struct.unpack("hhqqi4x", fcntl.fcntl(fd, fcntl.F_GETLK, query))
    except OSError:
        return None
    finally:
        os.close(fd)
    return None if kind == fcntl.F_UNLCK else pid  # this process's own locks never show


def upgrade(path: Path, version: int) -> None:
    """Bring an older file to SCHEMA_VERSION in one transaction, then VACUUM away its dead space.

    Runs on its own connection, with no engine of this process open on the file; a failure
    leaves the file as it was.
    """
    con = sqlite3.connect(path, isolation_level=None)  # explicit BEGIN: DDL is transactional
    try:
        con.execute("PRAGMA busy_timeout = 30000")
        con.execute("BEGIN IMMEDIATE")
        try:
            row = con.execute("SELECT value FROM demewalk_meta WHERE key = 'schema_version'").fetchone()
            if row is not None and row[0] == str(SCHEMA_VERSION):  # another process just did it
                con.execute("ROLLBACK")
                return
            other = _other_process_on(path)
            if other is not None:
                # An older demewalk still writing this file would fail on the new schema.
                raise StoreError(
                    f"{str(path)!r} has store schema version {version} and must be upgraded to "
                    f"{SCHEMA_VERSION}, but process {other} has it open (a run of an older demewalk?); "
                    f"open it again once that process has finished"
                )
            for step in range(version, SCHEMA_VERSION):
                UPGRADES[step](con)
            con.execute("UPDATE demewalk_meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),))
            con.execute("COMMIT")
        except BaseException:
            if con.in_transaction:  # some errors (disk full) have rolled it back already
                con.execute("ROLLBACK")
            raise
        try:
            con.execute("VACUUM")
            con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        except sqlite3.Error as err:  # the file is upgraded and sound, only larger than it need be
            warnings.warn(f"store {str(path)!r} upgraded but not vacuumed: {err}", stacklevel=4)
    finally:
        con.close()
