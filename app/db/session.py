"""Engines, sessions and start-up migrations for SQLite and PostgreSQL.

SQLite runs in WAL mode with ``synchronous=FULL`` by default (a committed row survives a power
cut) and a busy timeout, so concurrent writers wait instead of failing. ``synchronous=NORMAL``
(``TBM_SQLITE_SYNCHRONOUS``) skips the fsync of each commit: in WAL mode a committed row then
survives a crash of the process but not a power cut or a crash of the operating system. Write
transactions start with ``BEGIN IMMEDIATE``: a deferred transaction that reads first and then
writes can be refused at once with "database is locked" when another writer got in between, busy
timeout or not.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from importlib import resources
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from pydantic_core import to_json
from sqlalchemy import Connection, Engine, Select, create_engine, event, inspect, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger(__name__)

SQLITE_BUSY_TIMEOUT_MS = 10_000
_WRITE_OPTION = "tbm_write"
_SINGLE_READ_OPTION = "tbm_single_read"
_MIGRATION_LOCK = 0x7B3C_C0DE  # any constant shared by every process of the service
SQLITE_SYNCHRONOUS = ("FULL", "NORMAL")
# The service's Alembic revision lives in a table of its own: Alembic's default
# ``alembic_version`` is also where Optuna keeps its schema revision when its studies share the
# site's database, and each would read the other's revision as its own.
VERSION_TABLE = "tbm_alembic_version"
LEGACY_VERSION_TABLE = "alembic_version"


class JsonText(str):
    """A value already encoded as JSON text (a response's bytes, decoded), stored in a JSON
    column as it is instead of being encoded again."""


def encode_json(value: Any) -> str:
    """The JSON text of a JSON column's value: pydantic-core's encoder, a fifth of the CPU of
    ``json.dumps`` on a stored recommendation (its answer, request and lives), which the
    writer thread spends while the event loop waits for the GIL. Compact and UTF-8 as the
    responses are; read back it is the same value (NaN and infinities too). A
    :class:`JsonText` is stored as it is."""
    if isinstance(value, JsonText):
        return str.__str__(value)
    return to_json(value).decode()


def make_engine(url: str, sqlite_synchronous: str = "FULL") -> Engine:
    """An engine for ``url``; SQLite files get their folder created and the pragmas above."""
    if sqlite_synchronous not in SQLITE_SYNCHRONOUS:
        raise ValueError(f"sqlite_synchronous must be one of {SQLITE_SYNCHRONOUS}")
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        return create_engine(url, pool_pre_ping=True, json_serializer=encode_json)
    database = parsed.database
    if database and database != ":memory:" and not database.startswith("file:"):
        Path(database).expanduser().parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(
        url,
        connect_args={"timeout": SQLITE_BUSY_TIMEOUT_MS / 1000, "check_same_thread": False},
        json_serializer=encode_json,
    )

    @event.listens_for(engine, "connect")
    def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
        # Let SQLAlchemy's "begin" event, not the driver, decide when a transaction starts.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA synchronous={sqlite_synchronous}")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _sqlite_begin(conn: Any) -> None:
        options = conn.get_execution_options()
        if options.get(_WRITE_OPTION, False):
            conn.exec_driver_sql("BEGIN IMMEDIATE")
        elif not options.get(_SINGLE_READ_OPTION, False):
            conn.exec_driver_sql("BEGIN")
        # A single statement outside BEGIN is its own read transaction in SQLite (one
        # consistent snapshot), and the rollback at the end is then a no-op in the driver: two
        # statements fewer, each of which lets another thread take the GIL.

    return engine


class Database:
    """The service's engine with one session factory for reads and one for writes."""

    def __init__(self, url: str, sqlite_synchronous: str = "FULL") -> None:
        self.url = url
        self.engine = make_engine(url, sqlite_synchronous)
        # SQLite has one writer. Threads of this process that wait for it in SQLite's busy
        # handler sleep in growing steps (up to 100 ms) and wake late: under 16 concurrent
        # feedback writes that made p99 over a second. Waiting on a lock here instead, each
        # wakes as soon as the writer before it commits. Other processes still meet the busy
        # timeout; PostgreSQL locks rows, not the database, and gets no lock here.
        self._write_lock: AbstractContextManager[Any] = (
            threading.RLock() if self.engine.dialect.name == "sqlite" else nullcontext()
        )
        self._write_engine = self.engine.execution_options(**{_WRITE_OPTION: True})
        self._single_read_engine = self.engine.execution_options(**{_SINGLE_READ_OPTION: True})
        self._read = sessionmaker(self.engine, expire_on_commit=False)
        # first(): compiled statements, and each reading thread's own SQLite connection.
        self._compiled_reads: dict[Select[Any], _CompiledRead] = {}
        self._threads = threading.local()
        self._thread_connections: list[Any] = []
        self._thread_connections_lock = threading.Lock()
        self._generation = 0
        self._write = sessionmaker(self._write_engine, expire_on_commit=False)

    @property
    def backend(self) -> str:
        return self.engine.dialect.name

    @contextmanager
    def reading(self) -> Iterator[Session]:
        with self._read() as session:
            yield session

    @contextmanager
    def writing(self) -> Iterator[Session]:
        """A session whose transaction commits on leaving the block (rolled back on error)."""
        with self._write_lock, self._write() as session, session.begin():
            yield session

    @contextmanager
    def single_read(self) -> Iterator[Connection]:
        """A Core connection for ONE read statement on the hot path (an ORM session costs about
        twice the CPU per query there). On SQLite the statement runs without BEGIN, as its own
        read transaction: a second statement would see a different snapshot."""
        with self._single_read_engine.connect() as conn:
            yield conn

    def first(self, statement: Select[Any], params: dict[str, Any]) -> tuple[Any, ...] | None:
        """The first row of ONE read statement of the hot path (a tuple, None without one), its
        values converted as SQLAlchemy converts them. On SQLite the compiled statement runs on
        the calling thread's own driver connection, without a BEGIN (one snapshot): a pooled
        checkout, the execute machinery and the reset on return cost ten times the indexed
        read itself, and ``POST /recommend`` reads on the event loop. Elsewhere (PostgreSQL,
        called from a worker thread) it is :meth:`single_read`."""
        if self.backend != "sqlite":
            with self.single_read() as conn:
                row = conn.execute(statement, params).first()
            return None if row is None else tuple(row)
        compiled = self._compiled_reads.get(statement)
        if compiled is None:
            compiled = self._compiled_reads[statement] = _CompiledRead(statement, self.engine)
        connection = self._thread_connection()
        try:
            row = connection.execute(compiled.sql, compiled.values(params)).fetchone()
        except BaseException:
            self._drop_thread_connection()
            raise
        return None if row is None else compiled.convert(row)

    def _thread_connection(self) -> Any:
        held = getattr(self._threads, "connection", None)
        if held is not None and held[0] == self._generation:
            return held[1]
        # The pool's own connect (the pragmas of make_engine) and then the bare driver
        # connection, kept by this thread until dispose().
        fairy = self.engine.raw_connection()
        with self._thread_connections_lock:
            self._thread_connections.append(fairy)
        self._threads.connection = (self._generation, fairy.driver_connection)
        return fairy.driver_connection

    def _drop_thread_connection(self) -> None:
        # After an error the connection is not trusted again; the next read opens another.
        self._threads.connection = None

    @property
    def write_lock(self) -> AbstractContextManager[Any]:
        """The lock every write transaction of this process holds on SQLite (a no-op on
        PostgreSQL): code that writes past SQLAlchemy's Connection must hold it too."""
        return self._write_lock

    @contextmanager
    def write_connection(self) -> Iterator[Connection]:
        """A Core connection in a write transaction (``BEGIN IMMEDIATE`` on SQLite), committed
        on leaving the block, rolled back on error."""
        with self._write_lock, self._write_engine.begin() as conn:
            yield conn

    def ping(self) -> None:
        with self.engine.connect() as conn:
            conn.execute(text("SELECT 1"))

    def migrate(self) -> None:
        migrate(self.engine)

    def dispose(self) -> None:
        with self._thread_connections_lock:
            held, self._thread_connections = self._thread_connections, []
            self._generation += 1
        for fairy in held:
            try:
                fairy.close()
            except Exception:  # noqa: BLE001 - a broken connection is dropped either way
                log.warning("closing a reading thread's SQLite connection failed", exc_info=True)
        self.engine.dispose()


class _CompiledRead:
    """A read statement compiled for SQLite: its SQL, its parameters in order and the
    conversion of each result column (JSON, datetimes), as SQLAlchemy's execute does them."""

    def __init__(self, statement: Select[Any], engine: Engine) -> None:
        dialect = engine.dialect
        compiled = statement.compile(dialect=dialect)
        self.sql = compiled.string
        self.names = list(compiled.positiontup or [])
        bound = compiled.binds
        # Values the statement carries itself (a LIMIT's), used where params do not name them.
        self.own = {name: bound[name].effective_value for name in self.names
                    if not bound[name].required}
        self.bind_processors = [
            bound[name].type.dialect_impl(dialect).bind_processor(dialect) for name in self.names
        ]
        self.result_processors = [
            column.type.dialect_impl(dialect).result_processor(dialect, None)
            for column in statement.selected_columns
        ]

    def values(self, params: dict[str, Any]) -> list[Any]:
        own = self.own
        out = []
        for name, process in zip(self.names, self.bind_processors, strict=True):
            value = params[name] if name in params else own[name]
            out.append(value if process is None else process(value))
        return out

    def convert(self, row: tuple[Any, ...]) -> tuple[Any, ...]:
        return tuple(
            value if process is None else process(value)
            for value, process in zip(row, self.result_processors, strict=True)
        )


def alembic_config() -> Config:
    ini = Path(str(resources.files("app") / "alembic.ini"))
    config = Config(str(ini))
    config.set_main_option("script_location", str(ini.parent / "migrations"))
    return config


def adopt_legacy_revision(connection: Connection, script: ScriptDirectory) -> str | None:
    """Move the service's revision out of ``alembic_version`` into ``VERSION_TABLE``.

    Databases migrated before the service had its own version table hold its revision (0001,
    0002) in ``alembic_version``. Without this step the upgrade would find no revision in
    ``VERSION_TABLE`` and create the existing tables again. Rows of other Alembic users (Optuna)
    are left where they are; the table is dropped once it is empty. Returns the revision moved,
    or None when there was nothing to move. Runs in the caller's transaction.
    """
    tables = inspect(connection)
    if tables.has_table(VERSION_TABLE) or not tables.has_table(LEGACY_VERSION_TABLE):
        return None
    ours = {revision.revision for revision in script.walk_revisions()}
    legacy = connection.execute(text(f"SELECT version_num FROM {LEGACY_VERSION_TABLE}"))
    mine = [revision for revision in legacy.scalars() if revision in ours]
    if not mine:
        return None
    if len(mine) > 1:
        # The service's history is linear: two of its revisions at once is not a state it makes.
        raise RuntimeError(f"{LEGACY_VERSION_TABLE} holds several service revisions: {mine}")
    (revision,) = mine
    context = MigrationContext.configure(connection, opts={"version_table": VERSION_TABLE})
    context.stamp(script, revision)
    connection.execute(
        text(f"DELETE FROM {LEGACY_VERSION_TABLE} WHERE version_num = :revision"),
        {"revision": revision},
    )
    if connection.execute(text(f"SELECT COUNT(*) FROM {LEGACY_VERSION_TABLE}")).scalar() == 0:
        connection.execute(text(f"DROP TABLE {LEGACY_VERSION_TABLE}"))
    log.info("service revision %s moved from %s to %s", revision, LEGACY_VERSION_TABLE,
             VERSION_TABLE)
    return revision


def migrate(engine: Engine) -> None:
    """Bring the schema to the newest revision (a no-op when it is there already)."""
    config = alembic_config()
    # Several service processes may start at once on one database. On SQLite a deferred
    # transaction that reads the schema version and then writes is refused at once ("database
    # is locked", busy timeout or not) when another process migrates: BEGIN IMMEDIATE waits for
    # it instead. On PostgreSQL an advisory lock makes the others wait for the first to finish.
    with engine.execution_options(**{_WRITE_OPTION: True}).begin() as conn:
        if engine.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": _MIGRATION_LOCK})
        config.attributes["connection"] = conn
        command.upgrade(config, "head")
    log.info("database schema at head (%s)", engine.dialect.name)
