"""A rosbag2 sqlite3 storage file (database schema version 4) committed per flush.

The tables are rosbag2_storage_sqlite3's (``schema``, ``metadata``, ``topics``,
``message_definitions``, ``messages`` with its ``timestamp_idx``). Messages wait in memory
and go in with one transaction per :meth:`Sqlite3Storage.flush`: a transaction either
commits whole or is rolled back, so the database holds exactly the messages of the
committed flushes (``durable_counts``), whatever fails.

A transaction is committed by a thread of the storage's own, so that the recorder's
thread, which in a composed graph is the loop's, does not wait the milliseconds SQLite
takes to insert, index and sync a flush (the sqlite3 module releases the interpreter lock
while SQLite works). One commit runs at a time; :meth:`Sqlite3Storage.flush` waits for
the previous one and raises its error, if it failed.
"""

from __future__ import annotations

from pathlib import Path
import sqlite3
import threading

from cip_ros.bags.metadata import METADATA_VERSION, ROS_DISTRO
from cip_ros.core.scheduling import normal_scheduling

SCHEMA_VERSION = 4
"""rosbag2_storage_sqlite3's ``kDBSchemaVersion_``."""

_SCHEMA = """
CREATE TABLE schema(
  schema_version INTEGER PRIMARY KEY,
  ros_distro TEXT NOT NULL
);
CREATE TABLE metadata(
  id INTEGER PRIMARY KEY,
  metadata_version INTEGER NOT NULL,
  metadata TEXT NOT NULL
);
CREATE TABLE topics(
  id INTEGER PRIMARY KEY,
  name TEXT NOT NULL,
  type TEXT NOT NULL,
  serialization_format TEXT NOT NULL,
  offered_qos_profiles TEXT NOT NULL,
  type_description_hash TEXT NOT NULL
);
CREATE TABLE message_definitions(
  id INTEGER PRIMARY KEY,
  topic_type TEXT NOT NULL,
  encoding TEXT NOT NULL,
  encoded_message_definition TEXT NOT NULL,
  type_description_hash TEXT NOT NULL
);
CREATE TABLE messages(
  id INTEGER PRIMARY KEY,
  topic_id INTEGER NOT NULL,
  timestamp INTEGER NOT NULL,
  data BLOB NOT NULL
);
CREATE INDEX timestamp_idx ON messages (timestamp ASC);
"""

_INSERT = 'INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, ?)'


class Sqlite3Storage:
    """Write one rosbag2 sqlite3 database.

    Parameters
    ----------
    path : Path
        The database file to create; it must not exist.

    Raises
    ------
    OSError
        If the file exists already.
    sqlite3.Error
        If the database cannot be created.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        # Create the file exclusively first: sqlite3 would open an existing database.
        path.open('xb').close()
        self._conn = sqlite3.connect(f'file:{path}?mode=rw', uri=True, isolation_level=None,
                                     check_same_thread=False)
        try:
            self._conn.executescript(_SCHEMA)
            self._conn.execute('INSERT INTO schema (schema_version, ros_distro) VALUES (?, ?)',
                               (SCHEMA_VERSION, ROS_DISTRO))
        except sqlite3.Error:
            self._conn.close()
            raise
        self._rows: list[tuple[int, int, bytes]] = []
        self.durable_counts: dict[int, int] = {}
        """Messages per topic id in the committed transactions."""
        self.durable_start_ns: int | None = None
        self.durable_end_ns: int | None = None
        self._done = threading.Condition()
        self._batch: list[tuple[int, int, bytes]] | None = None
        """The rows the committer works on (None: it is idle)."""
        self._failed: list[tuple[int, int, bytes]] = []
        """The rows of a commit that failed: pending until discarded."""
        self._error: sqlite3.Error | None = None
        self._committer: threading.Thread | None = None
        self._stopping = False

    def add_definition(self, msgtype: str, encoding: str, msgdef: str, type_hash: str) -> None:
        """Insert a ``message_definitions`` row (committed at once)."""
        self._conn.execute(
            'INSERT INTO message_definitions (topic_type, encoding, encoded_message_definition,'
            ' type_description_hash) VALUES (?, ?, ?, ?)', (msgtype, encoding, msgdef, type_hash))

    def add_topic(self, name: str, msgtype: str, qos_text: str, type_hash: str) -> int:
        """Insert a ``topics`` row (committed at once); returns the topic id."""
        topic_id = len(self.durable_counts) + 1
        self._conn.execute('INSERT INTO topics VALUES (?, ?, ?, ?, ?, ?)',
                           (topic_id, name, msgtype, 'cdr', qos_text, type_hash))
        self.durable_counts[topic_id] = 0
        return topic_id

    def _uncommitted(self) -> list[tuple[int, int, bytes]]:
        with self._done:
            return [*self._failed, *(self._batch or ()), *self._rows]

    @property
    def pending_messages(self) -> int:
        """Messages not committed yet (queued, being committed, or of a failed commit)."""
        return len(self._uncommitted())

    def pending_counts(self) -> dict[int, int]:
        """Messages per topic id not committed yet (as :attr:`pending_messages`)."""
        counts: dict[int, int] = {}
        for topic_id, _, _ in self._uncommitted():
            counts[topic_id] = counts.get(topic_id, 0) + 1
        return counts

    def write(self, topic_id: int, log_time_ns: int, data: bytes | memoryview) -> None:
        """Queue one message (the bytes are copied)."""
        self._rows.append((topic_id, log_time_ns, bytes(data)))

    def flush(self) -> bool:
        """Hand the queued messages to the committer: one transaction, in its thread.

        Returns
        -------
        bool
            Whether anything was handed over.

        Raises
        ------
        sqlite3.Error
            If the previous transaction failed; it was rolled back and its messages are
            pending (:meth:`discard_pending`).
        """
        error = self.settle()
        if error is not None:
            raise error
        rows = self._rows
        if not rows:
            return False
        self._rows = []
        with self._done:
            self._batch = rows
            if self._committer is None:
                self._committer = threading.Thread(target=self._commit_loop,
                                                   name='sqlite3 committer', daemon=True)
                self._committer.start()
            self._done.notify_all()
        return True

    def settle(self) -> sqlite3.Error | None:
        """Wait for the committer; the error of its transaction if it failed (once)."""
        with self._done:
            while self._batch is not None:
                self._done.wait()
            error, self._error = self._error, None
        return error

    def _commit_loop(self) -> None:
        normal_scheduling()  # started by the recorder's callback: never ahead of the loop
        while True:
            with self._done:
                while self._batch is None and not self._stopping:
                    self._done.wait()
                if self._batch is None:
                    return
                rows = self._batch
            error = None
            try:
                self._commit(rows)
            except sqlite3.Error as err:
                error = err
            with self._done:
                if error is None:
                    self._committed(rows)
                else:
                    self._error = error
                    self._failed.extend(rows)
                self._batch = None
                self._done.notify_all()

    def _commit(self, rows: list[tuple[int, int, bytes]]) -> None:
        try:
            self._conn.execute('BEGIN')
            self._conn.executemany(_INSERT, rows)
            self._conn.execute('COMMIT')
        except sqlite3.Error:
            self._rollback()
            raise

    def _committed(self, rows: list[tuple[int, int, bytes]]) -> None:
        for topic_id, _, _ in rows:
            self.durable_counts[topic_id] = self.durable_counts.get(topic_id, 0) + 1
        times = [row[1] for row in rows]
        low, high = min(times), max(times)
        self.durable_start_ns = low if self.durable_start_ns is None else min(
            self.durable_start_ns, low)
        self.durable_end_ns = high if self.durable_end_ns is None else max(
            self.durable_end_ns, high)

    def discard_pending(self) -> int:
        """Forget the messages not committed (once the committer is idle); how many."""
        self.settle()
        with self._done:
            dropped = len(self._rows) + len(self._failed)
            self._rows, self._failed = [], []
        return dropped

    def stored_counts(self) -> dict[int, int]:
        """Messages per topic id as the database holds them (a full scan)."""
        self.settle()
        return {int(t): int(n) for t, n in self._conn.execute(
            'SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id')}

    def finish(self, metadata_text: str | None = None) -> bool:
        """Commit what is queued and the ``metadata`` row, then close.

        Returns
        -------
        bool
            Whether the queued messages went in (False: they were dropped, the database
            holds the earlier transactions).
        """
        complete = self.settle() is None
        rows, self._rows = self._rows, []
        try:
            if complete and rows:
                self._commit(rows)
                self._committed(rows)
        except sqlite3.Error:
            complete = False
        if not complete:
            self.discard_pending()
        if metadata_text is not None:
            try:
                self._conn.execute('INSERT INTO metadata (metadata_version, metadata) '
                                   'VALUES (?, ?)', (METADATA_VERSION, metadata_text))
            except sqlite3.Error:
                pass  # optional: rosbag2 reads metadata.yaml
        self.close()
        return complete

    def close(self) -> None:
        """Stop the committer, close the connection (uncommitted work is rolled back)."""
        self.settle()
        with self._done:
            self._stopping = True
            self._done.notify_all()
        if self._committer is not None:
            self._committer.join()
        try:
            self._conn.close()
        except sqlite3.Error:
            pass

    def _rollback(self) -> None:
        try:
            self._conn.execute('ROLLBACK')
        except sqlite3.Error:
            pass  # SQLite rolled back by itself (SQLITE_FULL, SQLITE_IOERR)
