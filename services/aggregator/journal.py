"""The alert journal: every transition appended to SQLite (WAL, synchronous FULL) before it is
published, so a restarted aggregator knows what is active and raises nothing twice.

A synchronous FULL commit waits for the disk: the aggregator journals the transitions of a
whole loop step in one transaction (``append_many``), not one per transition, and publishes
them only once that commit is back. ``commits`` counts the transactions this connection wrote.

The outbox holds the transitions journaled and not yet known to be out (services/aggregator/
outbox.py decides when one is): a crash, or a transition made while no router was reachable,
leaves them there for the restarted or reconnected aggregator to publish. At least once,
never lost: one published shortly before a crash is published again, unchanged (same
alert_id, state, t_s).

Other sinks (an Alertmanager, services/aggregator/alertmanager.py) read the transitions past a
cursor of their own in ``deliveries``, each on its own connection (WAL: readers beside the
writer), and move it once the sink has them."""

import sqlite3

from schemas.codec import JSON, decode, encode
from schemas.messages import Alert

ACTIVE_STATES = ("pending", "firing", "stale")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS transitions (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    wall_s REAL NOT NULL,
    alert_id TEXT NOT NULL,
    vessel TEXT NOT NULL,
    kind TEXT NOT NULL,
    side TEXT,
    level TEXT NOT NULL,
    state TEXT NOT NULL,
    t_s REAL NOT NULL,
    payload BLOB NOT NULL
);
CREATE INDEX IF NOT EXISTS transitions_by_alert ON transitions (alert_id, id);
CREATE INDEX IF NOT EXISTS transitions_by_time ON transitions (wall_s);
CREATE TABLE IF NOT EXISTS outbox (id INTEGER PRIMARY KEY REFERENCES transitions (id));
CREATE TABLE IF NOT EXISTS deliveries (sink TEXT PRIMARY KEY, last_id INTEGER NOT NULL);
"""


class Journal:
    def __init__(self, path: str) -> None:
        self.path = path
        self._db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)
        self.commits = 0

    def append(self, alert: Alert, wall_s: float) -> None:
        self.append_many([(alert, wall_s)])

    def append_many(self, rows) -> None:
        """(transition, wall_s) pairs, in order, with their outbox entries: one transaction,
        all or none (an error rolls it back and is raised)."""
        if not rows:
            return
        with self._db:  # committed on leaving, rolled back on an error
            self._db.execute("BEGIN")
            for alert, wall_s in rows:
                row = self._db.execute(
                    "INSERT INTO transitions (wall_s, alert_id, vessel, kind, side, level, state, t_s, payload)"
                    " VALUES (?,?,?,?,?,?,?,?,?)",
                    (
                        wall_s,
                        alert.alert_id,
                        alert.vessel,
                        alert.kind,
                        alert.side,
                        alert.level,
                        alert.state,
                        alert.t_s,
                        encode(alert, JSON),
                    ),
                )
                self._db.execute("INSERT INTO outbox (id) VALUES (?)", (row.lastrowid,))
        self.commits += 1

    def unpublished(self, after_id: int = 0) -> list[tuple[int, Alert]]:
        """The outbox past ``after_id``, (id, transition) in journal order."""
        rows = self._db.execute(
            "SELECT id, payload FROM transitions WHERE id IN (SELECT id FROM outbox WHERE id > ?) ORDER BY id",
            (after_id,),
        )
        return [(row[0], decode(row[1], JSON, Alert)) for row in rows]

    def published_through(self, last_id: int) -> None:
        """The outbox up to ``last_id`` is out."""
        self._db.execute("DELETE FROM outbox WHERE id <= ?", (last_id,))
        self.commits += 1

    def active(self) -> list[Alert]:
        """The latest transition of every alert that is still pending, firing or stale."""
        rows = self._db.execute(
            "SELECT payload FROM transitions WHERE id IN (SELECT MAX(id) FROM transitions GROUP BY alert_id)"
            f" AND state IN ({','.join('?' * len(ACTIVE_STATES))}) ORDER BY id",
            ACTIVE_STATES,
        )
        return [decode(row[0], JSON, Alert) for row in rows]

    # --- the cursors of other sinks ----------------------------------------------------
    def last_id(self) -> int:
        """The id of the newest transition (0: none yet)."""
        return self._db.execute("SELECT COALESCE(MAX(id), 0) FROM transitions").fetchone()[0]

    def after(self, after_id: int, limit: int) -> list[tuple[int, Alert]]:
        """Up to ``limit`` transitions past ``after_id``, (id, transition) in journal order."""
        rows = self._db.execute(
            "SELECT id, payload FROM transitions WHERE id > ? ORDER BY id LIMIT ?", (after_id, limit)
        )
        return [(row[0], decode(row[1], JSON, Alert)) for row in rows]

    def previous(self, alert_id: str, before_id: int) -> Alert | None:
        """The transition of ``alert_id`` before journal id ``before_id``, None for none."""
        row = self._db.execute(
            "SELECT payload FROM transitions WHERE alert_id = ? AND id < ? ORDER BY id DESC LIMIT 1",
            (alert_id, before_id),
        ).fetchone()
        return decode(row[0], JSON, Alert) if row else None

    def delivered(self, sink: str) -> int | None:
        """The id through which ``sink`` has the transitions, None for a sink never seen."""
        row = self._db.execute("SELECT last_id FROM deliveries WHERE sink = ?", (sink,)).fetchone()
        return row[0] if row else None

    def delivered_through(self, sink: str, last_id: int) -> None:
        self._db.execute(
            "INSERT INTO deliveries (sink, last_id) VALUES (?, ?)"
            " ON CONFLICT (sink) DO UPDATE SET last_id = excluded.last_id",
            (sink, last_id),
        )
        self.commits += 1

    def since(self, wall_s: float = 0.0, vessel: str | None = None) -> list[tuple[float, Alert]]:
        query, args = "SELECT wall_s, payload FROM transitions WHERE wall_s >= ?", [wall_s]
        if vessel:
            query, args = query + " AND vessel = ?", args + [vessel]
        return [(row[0], decode(row[1], JSON, Alert)) for row in self._db.execute(query + " ORDER BY id", args)]

    def close(self) -> None:
        self._db.close()
