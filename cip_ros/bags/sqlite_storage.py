"""A rosbag2 sqlite3 storage file (database schema version 4) committed per flush.

The tables are rosbag2_storage_sqlite3's (``schema``, ``metadata``, ``topics``,
``message_definitions``, ``messages`` with its ``timestamp_idx``). Messages wait in memory
and go in with one transaction per :meth:`Sqlite3Storage.flush`: a transaction either
commits whole or is rolled back, so the database holds exactly the messages of the
committed flushes (``durable_counts``), whatever fails.
"""

from __future__ import annotations

from pathlib import Path
import sqlite3

from cip_ros.bags.metadata import METADATA_VERSION, ROS_DISTRO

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

    @property
    def pending_messages(self) -> int:
        """Messages waiting for the next flush."""
        return len(self._rows)

    def pending_counts(self) -> dict[int, int]:
        """Messages per topic id waiting for the next flush."""
        counts: dict[int, int] = {}
        for topic_id, _, _ in self._rows:
            counts[topic_id] = counts.get(topic_id, 0) + 1
        return counts

    def write(self, topic_id: int, log_time_ns: int, data: bytes | memoryview) -> None:
        """Queue one message (the bytes are copied)."""
        self._rows.append((topic_id, log_time_ns, bytes(data)))

    def flush(self) -> bool:
        """Commit the queued messages in one transaction.

        Returns
        -------
        bool
            Whether anything was committed.

        Raises
        ------
        sqlite3.Error
            If the transaction fails; it is rolled back and the messages stay queued.
        """
        rows = self._rows
        if not rows:
            return False
        try:
            self._conn.execute('BEGIN')
            self._conn.executemany(_INSERT, rows)
            self._conn.execute('COMMIT')
        except sqlite3.Error:
            self._rollback()
            raise
        for topic_id, count in self.pending_counts().items():
            self.durable_counts[topic_id] = self.durable_counts.get(topic_id, 0) + count
        times = [row[1] for row in rows]
        low, high = min(times), max(times)
        self.durable_start_ns = low if self.durable_start_ns is None else min(
            self.durable_start_ns, low)
        self.durable_end_ns = high if self.durable_end_ns is None else max(
            self.durable_end_ns, high)
        self._rows = []
        return True

    def discard_pending(self) -> int:
        """Forget the queued messages; returns how many."""
        dropped = len(self._rows)
        self._rows = []
        return dropped

    def stored_counts(self) -> dict[int, int]:
        """Messages per topic id as the database holds them (a full scan)."""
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
        complete = True
        try:
            self.flush()
        except sqlite3.Error:
            self.discard_pending()
            complete = False
        if metadata_text is not None:
            try:
                self._conn.execute('INSERT INTO metadata (metadata_version, metadata) '
                                   'VALUES (?, ?)', (METADATA_VERSION, metadata_text))
            except sqlite3.Error:
                pass  # optional: rosbag2 reads metadata.yaml
        self.close()
        return complete

    def close(self) -> None:
        """Close the connection (uncommitted work is rolled back)."""
        try:
            self._conn.close()
        except sqlite3.Error:
            pass

    def _rollback(self) -> None:
        try:
            self._conn.execute('ROLLBACK')
        except sqlite3.Error:
            pass  # SQLite rolled back by itself (SQLITE_FULL, SQLITE_IOERR)
