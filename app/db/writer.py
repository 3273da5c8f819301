"""Group commit of recommendations: one writer thread, one transaction (one fsync) per batch.

With ``synchronous=FULL`` every SQLite commit waits for the disk (about 3.5 ms here), and
SQLite has a single writer: committing each recommendation in its request thread caps the
service at one fsync per request, and concurrent requests queue on the lock in SQLite's busy
handler, which sleeps. Here a request hands its row to the writer and waits until the batch
holding it is committed, so an answer still means "stored durably", but 16 concurrent requests
share one fsync.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import sqlite3
import threading
from concurrent.futures import Future
from typing import Any

from sqlalchemy.exc import IntegrityError

from app.db.models import Recommendation
from app.db.session import Database

log = logging.getLogger(__name__)

MAX_BATCH = 256
_STOP = object()
_INSERT = Recommendation.__table__.insert()


class WriterStoppedError(RuntimeError):
    pass


class StrokeTakenError(RuntimeError):
    """The row's (tbm_id, stroke) was stored by another request while this one was advised."""

    def __init__(self, tbm_id: str, stroke: int) -> None:
        super().__init__(f"stroke {stroke} of {tbm_id!r} is stored already")
        self.tbm_id = tbm_id
        self.stroke = stroke


def _keyed(row: dict[str, Any]) -> bool:
    return row.get("tbm_id") is not None and row.get("stroke") is not None


class RecommendationWriter:
    def __init__(self, database: Database, store_timeout_s: float = 30.0) -> None:
        self.database = database
        self.store_timeout_s = store_timeout_s
        self._sqlite = _SqliteInsert(database) if database.backend == "sqlite" else None
        self._queue: queue.Queue[Any] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="recommendation-writer", daemon=True)
        self._accepting = True
        self._thread.start()

    def store(self, row: dict[str, Any]) -> None:
        """Insert one recommendation; return once it is committed (raise if it was not)."""
        self.submit(row).result(timeout=self.store_timeout_s)

    def submit(self, row: dict[str, Any]) -> Future[None]:
        """Hand one recommendation to the writer; the future is done once it is committed.
        The event loop can go on with the answer meanwhile and then :meth:`committed` it."""
        if not self._accepting:
            raise WriterStoppedError("the service is shutting down")
        done: Future[None] = Future()
        self._queue.put((row, done))
        return done

    async def committed(self, done: Future[None]) -> None:
        """Wait on the event loop, without a worker thread, for a :meth:`submit`'s commit (raise
        if it failed): each handoff between threads costs a scheduler wake-up, several
        milliseconds on busy shared cores."""
        await asyncio.wait_for(asyncio.wrap_future(done), timeout=self.store_timeout_s)

    def close(self) -> None:
        """Commit what is queued, then stop the thread."""
        self._accepting = False
        self._queue.put(_STOP)
        self._thread.join(timeout=60)
        if self._sqlite is not None:
            self._sqlite.close()

    def _run(self) -> None:
        stopping = False
        while not stopping:
            item = self._queue.get()
            if item is _STOP:
                break
            batch = [item]
            while len(batch) < MAX_BATCH:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is _STOP:
                    stopping = True
                    break
                batch.append(item)
            self._commit(batch)

    def _commit(self, batch: list[tuple[dict[str, Any], Future[None]]]) -> None:
        try:
            self._insert([row for row, _ in batch])
        except Exception as err:  # noqa: BLE001 - retried one by one so one bad row fails alone
            if len(batch) > 1:
                for item in batch:
                    self._commit([item])
                return
            row, done = batch[0]
            if _keyed(row) and isinstance(err, IntegrityError | sqlite3.IntegrityError):
                # Another request (this process or another worker) stored the key first: the
                # route reads what is stored and answers a replay or a 409.
                log.info("stroke %s of %s is stored already", row["stroke"], row["tbm_id"])
                done.set_exception(StrokeTakenError(row["tbm_id"], row["stroke"]))
                return
            log.exception("cannot store recommendation %s", row.get("id"))
            done.set_exception(RuntimeError("the recommendation could not be stored"))
            return
        for _, done in batch:
            done.set_result(None)

    def _insert(self, rows: list[dict[str, Any]]) -> None:
        if self._sqlite is not None:
            self._sqlite.insert(rows)
            return
        # A Core insert (executemany) on a connection, not the ORM's bulk insert through a
        # session: a third less CPU per batch, and this thread holds the GIL that the event loop
        # needs while it runs Python. The rows' keys are the column names.
        with self.database.write_connection() as conn:
            conn.execute(_INSERT, rows)


class _SqliteInsert:
    """The batch insert on SQLite through the driver's own connection, with SQLAlchemy's
    compiled statement and its type conversions (so the stored values are the ones a Core
    insert writes, which a test checks), but without its per-execute machinery: a pooled
    checkout, a BEGIN, the execute, the commit and the reset on return cost about 0.3 ms of CPU
    per batch, four times the insert itself, and at one client that is one batch per request.
    The connection is the writer thread's own, opened on first use and again after an error."""

    def __init__(self, database: Database) -> None:
        self.database = database
        dialect = database.engine.dialect
        columns = list(Recommendation.__table__.columns)
        compiled = _INSERT.compile(dialect=dialect, column_keys=[c.name for c in columns])
        self.sql = compiled.string
        by_name = {c.name: c for c in columns}
        self.columns = [
            (name, by_name[name].type.dialect_impl(dialect).bind_processor(dialect))
            for name in compiled.positiontup or []
        ]
        self._connection: Any = None

    def insert(self, rows: list[dict[str, Any]]) -> None:
        values = [
            [row[name] if process is None else process(row[name]) for name, process in self.columns]
            for row in rows
        ]
        with self.database.write_lock:
            if self._connection is None:
                self._connection = self.database.engine.raw_connection()
            cursor = self._connection.cursor()
            began = False
            try:
                # The engine's connections run in the driver's autocommit mode (session.py):
                # the transaction is spelled out, IMMEDIATE as in every write of the service.
                cursor.execute("BEGIN IMMEDIATE")
                began = True
                cursor.executemany(self.sql, values)
                cursor.execute("COMMIT")
            except BaseException:
                try:
                    if began:
                        cursor.execute("ROLLBACK")
                    cursor.close()
                finally:
                    self.close()
                raise
            cursor.close()

    def close(self) -> None:
        connection, self._connection = self._connection, None
        if connection is not None:
            try:
                connection.close()
            except Exception:  # noqa: BLE001 - a broken connection is dropped either way
                log.warning("closing the writer's SQLite connection failed", exc_info=True)
