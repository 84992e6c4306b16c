"""The SQLite file under the store: opened once per process, in WAL mode, its errors made StoreErrors.

One SQLite file in WAL mode. Durability: synchronous=NORMAL survives a killed process (the case
that matters); after a power cut the file is still consistent but may have lost the last few
evaluations, which a resumed run recomputes identically. A new file gets the current schema; an
older one is upgraded (migrations.py); a newer one, a foreign database or a file that is not
SQLite is refused with a StoreError that says so. Driver errors (disk full, damage, locks) come
out as one StoreError each, never as a driver traceback.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Final, Self

from sqlalchemy import create_engine, event, inspect
from sqlalchemy import exc as sa_exc
from sqlalchemy.engine import Engine as SAEngine
from sqlalchemy.orm import Session, sessionmaker

from demewalk.master.store import migrations
from demewalk.master.store.schema import SCHEMA_VERSION, Base, MetaRow, StoreError

_SQLITE_MAGIC: Final = b"SQLite format 3\x00"

#: How many Stores of this process have each file (real path) open; guarded by _OPEN_LOCK.
_OPEN_HERE: collections.Counter[str] = collections.Counter()
_OPEN_LOCK = threading.Lock()


class StoreFile:
    """One store file opened: its engine, schema and transactions; the reads and writes build on it.

    Use as a context manager, or call close().
    """

    def __init__(self, path: str | Path, *, create: bool = True) -> None:
        self.path = Path(path)
        self._key = os.path.realpath(self.path)
        with _OPEN_LOCK:
            # A file this process already has open through SQLite is never opened by other means:
            # closing that descriptor would drop every POSIX lock SQLite holds on it, and other
            # processes would stop seeing this one's commits (a second Store in a live master did).
            checked = _OPEN_HERE[self._key] > 0
            _OPEN_HERE[self._key] += 1
        try:
            if self.path.exists():
                if not checked:
                    self._check_header()
            elif not create:
                raise StoreError(f"store {str(self.path)!r} does not exist")
            self._engine: SAEngine = create_engine(f"sqlite:///{self.path}")
            event.listen(self._engine, "connect", _on_connect)
            self._session = sessionmaker(self._engine, expire_on_commit=False)
            try:
                with self._guard():
                    self._open_schema(create)
            except BaseException:
                self._engine.dispose()
                raise
        except BaseException:
            self._forget()
            raise
        self._closed = False

    def _forget(self) -> None:
        with _OPEN_LOCK:
            _OPEN_HERE[self._key] -= 1
            if _OPEN_HERE[self._key] <= 0:
                del _OPEN_HERE[self._key]

    def _check_header(self) -> None:
        try:
            with self.path.open("rb") as fh:
                head = fh.read(len(_SQLITE_MAGIC))
        except OSError as err:
            raise StoreError(f"cannot read store {str(self.path)!r}: {err}") from None
        if head and head != _SQLITE_MAGIC:
            raise StoreError(f"{str(self.path)!r} is not a SQLite database (a demewalk store is one)")

    def _open_schema(self, create: bool) -> None:
        tables = set(inspect(self._engine).get_table_names())
        if MetaRow.__tablename__ not in tables:
            if tables:
                raise StoreError(
                    f"{str(self.path)!r} is a SQLite database but not a demewalk store "
                    f"(it has tables {', '.join(sorted(tables))} and no {MetaRow.__tablename__})"
                )
            if not create:
                # Empty: either not a store, or one another process is creating right now; a
                # reader must not race it to create the schema.
                raise StoreError(f"store {str(self.path)!r} has no tables yet (being created, or not a store)")
            if self._create_schema():
                return
        version = self._schema_version()
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{str(self.path)!r} has store schema version {version}, newer than this demewalk's "
                f"{SCHEMA_VERSION}; open it with a newer demewalk"
            )
        if version < SCHEMA_VERSION:
            self._engine.dispose()  # the upgrade and VACUUM run on their own connection
            migrations.upgrade(self.path, version)
        Base.metadata.create_all(self._engine)  # tables added within this version, if any

    def _create_schema(self) -> bool:
        """Create the tables and the version row; False if another process created them first."""
        try:
            Base.metadata.create_all(self._engine)
            with self._session.begin() as s:
                s.add(MetaRow(key="schema_version", value=str(SCHEMA_VERSION)))
        except (sa_exc.OperationalError, sa_exc.IntegrityError) as err:
            # Two processes creating one new file: the loser finds a table or the version row there.
            if "already exists" not in str(err) and "UNIQUE" not in str(err):
                raise
            return False
        return True

    def _schema_version(self) -> int:
        """The file's schema version, waiting briefly for a store another process is creating."""
        deadline = time.monotonic() + 5.0
        while True:
            with self._session() as s:
                row = s.get(MetaRow, "schema_version")
            if row is not None and row.value.isdigit():
                return int(row.value)
            if time.monotonic() > deadline:
                raise StoreError(f"{str(self.path)!r} has no readable schema version")
            time.sleep(0.05)

    @contextlib.contextmanager
    def _guard(self) -> Iterator[None]:
        # Turn the driver's errors (corrupt file, locked database, disk full) into one clear error.
        try:
            yield
        except (sa_exc.DBAPIError, sqlite3.Error) as err:
            orig = getattr(err, "orig", err)
            code = getattr(orig, "sqlite_errorcode", None)
            code = code & 0xFF if isinstance(code, int) else None  # the primary code of an extended one
            if code == sqlite3.SQLITE_FULL:
                # The failed transaction is rolled back whole; everything before it is in the file.
                raise StoreError(
                    f"store {str(self.path)!r}: the disk is full ({_free_space(self.path)} left on its "
                    "filesystem); what was committed is kept: free space and run the same command to resume"
                ) from None
            if code in (sqlite3.SQLITE_CORRUPT, sqlite3.SQLITE_NOTADB):
                raise StoreError(f"store {str(self.path)!r} is damaged ({orig}); restore it from a copy") from None
            raise StoreError(f"store {str(self.path)!r}: {type(orig).__name__}: {orig}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:  # a stored text damaged in place
            raise StoreError(f"store {str(self.path)!r} is damaged (a stored value: {err}); restore it from a "
                             "copy") from None

    def check_integrity(self) -> None:
        """Read every page of the file (SQLite's quick_check); StoreError naming the damage if any.

        It finds damaged page structure (headers, cell pointers, overflow chains, the free list),
        which is what bytes overwritten on disk almost always break; bytes changed inside one row's
        value, with the structure intact, would need checksums the file does not keep.
        """
        with self._guard(), self._engine.connect() as con:
            rows = [str(r[0]) for r in con.exec_driver_sql("PRAGMA quick_check(3)")]
        if rows != ["ok"]:
            # One line: SQLite's report has a line per problem under a "*** in database" heading.
            found = [p.strip() for r in rows for p in r.splitlines() if p.strip() and not p.startswith("***")]
            raise StoreError(
                f"store {str(self.path)!r} is damaged ({'; '.join(found[:3])}); a run in it cannot be resumed "
                "safely: restore the file from a copy"
            )

    @contextlib.contextmanager
    def _tx(self) -> Iterator[Session]:
        with self._guard(), self._session.begin() as s:
            yield s

    @contextlib.contextmanager
    def transaction(self) -> Iterator[Session]:
        """One transaction over the file's tables: a consistent snapshot to read, all or nothing to write.

        For whole-run reads and writes (archives); the driver's errors come out as StoreError.
        """
        with self._tx() as s:
            yield s

    def close(self) -> None:
        """Release the file."""
        self._engine.dispose()
        if not self._closed:
            self._closed = True
            self._forget()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _free_space(path: Path) -> str:
    """The space left on the filesystem that holds path, for a message."""
    try:
        st = os.statvfs(path.parent)
    except OSError:
        return "unknown space"
    return f"{st.f_bavail * st.f_frsize / 1e6:.1f} MB"


def _on_connect(dbapi_conn: Any, _record: Any) -> None:
    cur = dbapi_conn.cursor()
    try:
        cur.execute("PRAGMA busy_timeout = 30000")  # ms: readers (status, plots) may hold the file
        cur.execute("PRAGMA journal_mode = WAL")
        cur.execute("PRAGMA synchronous = NORMAL")
        cur.execute("PRAGMA foreign_keys = ON")
    finally:
        cur.close()

