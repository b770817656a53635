"""The fast sqlite3 route: the ``messages`` table in storage order, a block of rows at a time.

One ``SELECT`` over the wanted topics in ``id`` order (the table's own order, no sort),
fetched :data:`BATCH_ROWS` rows at a time; each block is split per topic and grouped by
message length with C-level operations. The catalogue comes from the ``topics`` and
``message_definitions`` tables.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
import sqlite3

import numpy as np

from cip_ros.analysis.decoding import raw_from_bytes, RawMessages
from cip_ros.bags.errors import BagError


def connect(path: Path) -> sqlite3.Connection:
    """A read-only connection to a bag's database.

    Raises
    ------
    BagError
        If it cannot be opened.
    """
    try:
        return sqlite3.connect(f'file:{path}?mode=ro', uri=True)
    except sqlite3.Error as err:
        msg = f'cannot open {path}: {err}'
        raise BagError(msg) from err


def read_topics(path: Path) -> dict[int, tuple[str, str, str, str]]:
    """Topic id to (name, type, definition encoding, definition text).

    Raises
    ------
    BagError
        If the tables cannot be read.
    """
    conn = connect(path)
    try:
        definitions = {str(t): (str(e), str(d)) for t, e, d in conn.execute(
            'SELECT topic_type, encoding, encoded_message_definition FROM message_definitions')}
        return {int(i): (str(n), str(t), *definitions.get(str(t), ('', '')))
                for i, n, t in conn.execute('SELECT id, name, type FROM topics')}
    except sqlite3.Error as err:
        msg = f'cannot read the topics of {path}: {err}'
        raise BagError(msg) from err
    finally:
        conn.close()


def iter_batches(path: Path, wanted: Mapping[int, str],
                 batch_rows: int) -> Iterator[dict[str, list[RawMessages]]]:
    """Raw messages of the ``wanted`` topics (id -> name), ``batch_rows`` rows a batch.

    Raises
    ------
    BagError
        If the messages cannot be read.
    """
    if not wanted:
        return
    conn = connect(path)
    ids = ', '.join(str(int(i)) for i in wanted)
    try:
        cursor = conn.execute('SELECT id, topic_id, timestamp, data FROM messages '
                              f'WHERE topic_id IN ({ids}) ORDER BY id')
        while rows := cursor.fetchmany(batch_rows):
            yield _split(rows, wanted)
    except sqlite3.Error as err:
        msg = f'cannot read messages of {path}: {err!r}'
        raise BagError(msg) from err
    finally:
        conn.close()


def _split(rows: list[tuple[int, int, int, bytes]],
           wanted: Mapping[int, str]) -> dict[str, list[RawMessages]]:
    seq, topic_ids, log_ns, datas = zip(*rows, strict=True)
    topics = np.fromiter(topic_ids, dtype=np.int64, count=len(rows))
    batch: dict[str, list[RawMessages]] = {}
    for topic_id, name in wanted.items():
        index = np.flatnonzero(topics == topic_id)
        if not index.size:
            continue
        if index.size == len(rows):
            pick_seq, pick_log, pick_data = list(seq), list(log_ns), list(datas)
        else:
            pick_seq = [seq[i] for i in index]
            pick_log = [log_ns[i] for i in index]
            pick_data = [datas[i] for i in index]
        batch[name] = list(raw_from_bytes(pick_log, pick_seq, pick_data))
    return batch
