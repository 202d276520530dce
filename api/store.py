"""The run store: simulation runs, their trajectories and rendered plots.

Three tables (SQLAlchemy 2.0, any database SQLAlchemy supports; SQLite in WAL
mode by default):

``runs``
    One row per run: public id, status, timestamps, the scenario body, the
    options, and the JSON of the outcome (equilibrium, final dispatch,
    diagnostics, stability report) or of the error. ``seq`` orders the runs
    (newest first) and is the key of the listing cursor.
``trajectories``
    The layout of a succeeded run's tidy trajectories (columns, units, sample
    times and the first row of each sample), kept out of the run row so that
    listings and status polls stay light.
``trajectory_blocks``
    The values: each column in blocks of rows (:mod:`api.results`), so that a
    page or a stream reads the blocks it needs, one at a time, never the whole
    table. Stores written before this layout (one blob per run) are converted
    when the store opens.
``plots``
    PNG renderings, cached on first request.
``store_checks``
    Rows written, read back and deleted by :meth:`RunStore.check` (the health check).
``servers``
    One row per live server process sharing the store: its id, its home (host
    and data directory), its pid and its lease (renewed every few seconds by
    :meth:`RunStore.renew`). Each run records the server that runs it.

Several servers may share one store. A run left queued or running is failed as
orphaned (:meth:`RunStore.recover_orphans`) only when its server is gone: its
lease has expired, its row is missing, or it is a previous process of the same
home whose pid no longer exists; never while its server renews its lease.
Leases are compared with the clock of the server that checks them, so the
servers' clocks must agree to well within a lease (NTP).

Every run has an ``owner``: the digest of the API key that created it (None on
a server without keys). Reads and deletes may be restricted to one owner.

Storage faults never pass silently: any database or file-system error becomes
:class:`StoreError` with a one-line reason. For SQLite files the store also
notices a database file deleted or replaced while the server runs (an open
connection would go on writing to the unlinked file, and a new one would
create an empty database): connections open the file in ``mode=rw`` (never
creating it), and every transaction first checks that the path still names the
file opened at start, and that the file's permissions did not change since the
last transaction (else the kept write connection is closed and the next one opens
the file anew, so that a store made read-only fails at once).

Deleting a run deletes its trajectories and plots in the same transaction
(and by ``ON DELETE CASCADE`` where the database enforces foreign keys).

Why one module: every statement on these tables goes through the same file check,
connections and error mapping (:meth:`RunStore._read`, :meth:`RunStore._write`,
:meth:`RunStore._session`), and the lease rules decide which runs a write may touch;
split apart, a statement could bypass the check that the file is still the one opened.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import socket
import sqlite3
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, ClassVar

import orjson
from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    String,
    bindparam,
    create_engine,
    delete,
    event,
    func,
    insert,
    inspect,
    select,
    text,
    update,
)
from sqlalchemy.engine import URL, Connection, Engine, make_url
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker
from sqlalchemy.pool import QueuePool, StaticPool

from .results import EncodedTrajectories, decode_npz, encode_trajectories

__all__ = ["ACTIVE", "STATUSES", "RunRecord", "RunStore", "StoreAddress", "StoreError"]

STATUSES = ("queued", "running", "succeeded", "failed")
ACTIVE = ("queued", "running")
INTERRUPTED = "the server stopped while the run was in progress"
#: Why a run is failed when its server's lease expired (the server may be dead or cut off).
LAPSED = "the server running it stopped renewing its lease while the run was in progress"
#: The encoding of trajectories stored as a layout and column blocks.
BLOCKED = "blocks-v1"


class StoreError(Exception):
    """The run store cannot be read or written; ``reason`` says why, in one line, and
    ``busy`` whether SQLite refused because another connection held a lock."""

    def __init__(self, reason: str, busy: bool = False):
        self.reason = reason
        self.busy = busy
        super().__init__(reason)


def _reason(exc: BaseException) -> str:
    """The first line of the database driver's message (not SQLAlchemy's wrapper)."""
    orig = getattr(exc, "orig", None)
    text_ = str(orig if orig is not None else exc).strip() or type(exc).__name__
    return text_.splitlines()[0][:300]


class Base(DeclarativeBase):
    pass


class Run(Base):
    __tablename__ = "runs"
    __table_args__: ClassVar[dict[str, Any]] = {"sqlite_autoincrement": True}

    seq: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    id: Mapped[str] = mapped_column(String(32), unique=True, index=True)
    status: Mapped[str] = mapped_column(String(16), index=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    scenario_name: Mapped[str] = mapped_column(String(200))
    owner: Mapped[str | None] = mapped_column(String(64), index=True, nullable=True)
    server: Mapped[str | None] = mapped_column(String(32), nullable=True)
    n_units: Mapped[int] = mapped_column(Integer)
    scenario: Mapped[dict[str, Any]] = mapped_column(JSON)
    options: Mapped[dict[str, Any]] = mapped_column(JSON)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    #: The run's public JSON, encoded once by whoever stored its outcome (None until it
    #: finished, and for runs failed in bulk as orphaned): answered as it is.
    public: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True, deferred=True)


class Trajectory(Base):
    __tablename__ = "trajectories"

    run_seq: Mapped[int] = mapped_column(
        ForeignKey("runs.seq", ondelete="CASCADE"), primary_key=True
    )
    encoding: Mapped[str] = mapped_column(String(16))
    data: Mapped[bytes] = mapped_column(LargeBinary)


class TrajectoryBlock(Base):
    __tablename__ = "trajectory_blocks"

    run_seq: Mapped[int] = mapped_column(
        ForeignKey("runs.seq", ondelete="CASCADE"), primary_key=True
    )
    column: Mapped[int] = mapped_column(Integer, primary_key=True)
    block: Mapped[int] = mapped_column(Integer, primary_key=True)
    data: Mapped[bytes] = mapped_column(LargeBinary)


class Plot(Base):
    __tablename__ = "plots"

    run_seq: Mapped[int] = mapped_column(
        ForeignKey("runs.seq", ondelete="CASCADE"), primary_key=True
    )
    kind: Mapped[str] = mapped_column(String(32), primary_key=True)
    png: Mapped[bytes] = mapped_column(LargeBinary)


class StoreCheck(Base):
    __tablename__ = "store_checks"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    token: Mapped[str] = mapped_column(String(32), index=True)
    checked_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))


class ServerLease(Base):
    __tablename__ = "servers"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    home: Mapped[str] = mapped_column(String(1000))
    pid: Mapped[int] = mapped_column(Integer)
    started_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))
    renewed_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))
    lease_s: Mapped[float] = mapped_column(Float)
    #: Incremented by every renewal, so that a lease found expired is removed only if it
    #: was not renewed meanwhile.
    beats: Mapped[int] = mapped_column(Integer)


_RUNS = Run.__table__
#: The columns of a :class:`RunRecord` (all but the encoded public JSON).
_RECORD = [c for c in _RUNS.c if c.name != "public"]
# The statements of every request, built once: building a select took longer than
# running it on SQLite.
_INSERT_RUN = insert(_RUNS)
_RUN = select(*_RECORD).where(_RUNS.c.id == bindparam("run_id"))
_OWN_RUN = _RUN.where(_RUNS.c.owner == bindparam("owner"))
_PUBLIC = select(_RUNS.c.public).where(_RUNS.c.id == bindparam("run_id"))
_OWN_PUBLIC = _PUBLIC.where(_RUNS.c.owner == bindparam("owner"))
#: The columns a new run is inserted with (all of a record's but its key).
_NEW_RUN = tuple(c.name for c in _RECORD if c.name != "seq")


class _Statement:
    """A Core statement compiled once for a dialect with a positional paramstyle, to run
    on the driver's connection: SQLAlchemy's SQL, and its conversions of the values.

    A one-row statement executed through a Core connection spent most of its time around
    the driver's call (the compiled cache, the processing of its parameters, the result
    and the connection's events); the two statements of every run on a SQLite store
    (its insert, the read of its public JSON) go to the driver directly.

    Examples
    --------
    >>> from sqlalchemy.dialects import sqlite
    >>> _Statement(_PUBLIC, sqlite.dialect()).sql
    'SELECT runs.public \\nFROM runs \\nWHERE runs.id = ?'
    >>> when = dt.datetime(2026, 1, 2, 3, 4, 5, 6, tzinfo=dt.UTC)
    >>> insert_run = _Statement(_INSERT_RUN, sqlite.dialect(), ("id", "created_at"))
    >>> insert_run.parameters({"id": "abc", "created_at": when})
    ('abc', '2026-01-02 03:04:05.000006')
    """

    def __init__(self, statement: Any, dialect: Any, keys: Sequence[str] | None = None):
        compiled = statement.compile(dialect=dialect, column_keys=keys)
        if compiled.positiontup is None:
            raise ValueError(f"{dialect.name}'s paramstyle is not positional")
        self.sql: str = compiled.string
        self.names: tuple[str, ...] = tuple(compiled.positiontup)
        self.processors = tuple(
            compiled.binds[name].type.dialect_impl(dialect).bind_processor(dialect)
            for name in self.names
        )

    def parameters(self, values: Mapping[str, Any]) -> tuple[Any, ...]:
        """The driver's parameters for ``values`` (by bind name), in their order."""
        return tuple(
            values[name] if process is None else process(values[name])
            for name, process in zip(self.names, self.processors, strict=True)
        )


@dataclass(frozen=True)
class _Direct:
    """A SQLite file's statements of every run, run on the driver (:class:`_Statement`):
    a run's insert and the read of its public JSON (by anyone, by its owner)."""

    insert_run: _Statement
    public: _Statement
    own_public: _Statement

    @classmethod
    def of(cls, dialect: Any) -> _Direct:
        return cls(_Statement(_INSERT_RUN, dialect, _NEW_RUN), _Statement(_PUBLIC, dialect),
                   _Statement(_OWN_PUBLIC, dialect))  # fmt: skip


def _pid_gone(pid: int) -> bool:
    """Whether no process ``pid`` exists on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # it exists, owned by someone else
        return False
    return False


@dataclass(frozen=True)
class RunRecord:
    """A run as stored (detached from any session)."""

    seq: int
    id: str
    status: str
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    scenario_name: str
    n_units: int
    scenario: dict[str, Any]
    options: dict[str, Any]
    result: dict[str, Any] | None
    error: dict[str, Any] | None
    owner: str | None = None
    server: str | None = None

    @classmethod
    def of(cls, run: Any) -> RunRecord:
        """The record of a ``Run`` or of a row with its columns."""
        return cls(
            seq=run.seq,
            id=run.id,
            status=run.status,
            created_at=_aware(run.created_at),
            started_at=_aware(run.started_at),
            finished_at=_aware(run.finished_at),
            scenario_name=run.scenario_name,
            n_units=run.n_units,
            scenario=run.scenario,
            options=run.options,
            result=run.result,
            error=run.error,
            owner=run.owner,
            server=run.server,
        )


def _by_id(anyone: Any, owned: Any, run_id: str, owner: str | None) -> tuple[Any, dict[str, Any]]:
    """A statement by run id (of ``owner`` only, when given) with its parameters."""
    if owner is None:
        return anyone, {"run_id": run_id}
    return owned, {"run_id": run_id, "owner": owner}


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _aware(value: dt.datetime | None) -> Any:
    # SQLite hands back naive datetimes; everything is stored in UTC.
    if value is not None and value.tzinfo is None:
        return value.replace(tzinfo=dt.UTC)
    return value


def sqlite_file(url: str | URL) -> str | None:
    """The database file of a SQLite URL (None for other databases and in-memory SQLite)."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        return None
    database = parsed.database
    if database in (None, "", ":memory:") or str(database).startswith("file:"):
        return None
    return str(database)


def _json_text(value: Any) -> str:
    """A JSON column's text: orjson's (the stored results are a run's largest JSON, written
    once and read by every poll), :mod:`json`'s for what orjson refuses (integers beyond
    64 bits)."""
    try:
        return orjson.dumps(value, option=orjson.OPT_NON_STR_KEYS).decode()
    except (orjson.JSONEncodeError, TypeError):
        return json.dumps(value)


@dataclass(frozen=True)
class StoreAddress:
    """How another process of this machine opens the store a server opened: its URL and,
    for a SQLite file, the file's identity (device, inode), so that it never writes to a
    file that replaced the server's (:meth:`RunStore.attach`)."""

    url: str
    identity: tuple[int, int] | None


def _engine(url: str, create: bool = True) -> Engine:
    parsed = make_url(url)
    kwargs: dict[str, Any] = {}
    sqlite = parsed.get_backend_name() == "sqlite"
    path = sqlite_file(parsed)
    if sqlite:
        kwargs["connect_args"] = {"check_same_thread": False, "timeout": 30}
        if parsed.database in (None, "", ":memory:"):
            # One shared connection, or every thread would see its own empty database.
            kwargs["poolclass"] = StaticPool
    if path is not None:
        # Create the file once, here; connections then open it read-write without ever
        # creating it, so that a deleted database is an error, not a new empty one. One
        # write connection is kept (opening one with its pragmas was a fifth of a one-row
        # write); every transaction first checks that the path still names the file opened
        # and that its permissions did not change (else the kept connection is closed and
        # the next one opened anew, so that a store made read-only fails at once).
        if create:
            sqlite3.connect(path).close()
        kwargs.update(poolclass=QueuePool, pool_size=1, max_overflow=-1)
        parsed = parsed.set(database=f"file:{path}", query={**parsed.query, "mode": "rw",
                                                           "uri": "true"})  # fmt: skip
    engine = create_engine(parsed, json_serializer=_json_text, json_deserializer=orjson.loads,
                           **kwargs)  # fmt: skip
    if sqlite:

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
            cursor = dbapi_connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.close()

    return engine


def _reader(path: str, url: str, size: int = 4, timeout_s: float = 30) -> Engine:
    """Pooled read-only connections to a SQLite file: reads need no connection of their
    own (writes share one kept connection), and every read first checks that the path
    still names the file opened (:meth:`RunStore._check_file`). A read waits up to
    ``timeout_s`` for a lock (0: it fails at once with ``SQLITE_BUSY`` instead)."""
    parsed = make_url(url).set(database=f"file:{path}", query={"mode": "ro", "uri": "true"})
    return create_engine(parsed, poolclass=QueuePool, pool_size=size, max_overflow=-1,
                         connect_args={"check_same_thread": False, "timeout": timeout_s},
                         json_serializer=_json_text, json_deserializer=orjson.loads)  # fmt: skip


def _busy(exc: BaseException) -> bool:
    """Whether SQLite refused ``exc``'s statement because a lock was held."""
    orig = getattr(exc, "orig", exc)
    code = getattr(orig, "sqlite_errorcode", None)
    return code is not None and code & 0xFF in (sqlite3.SQLITE_BUSY, sqlite3.SQLITE_LOCKED)


class RunStore:
    """Persistent runs behind a SQLAlchemy engine.

    Parameters
    ----------
    url : str
        SQLAlchemy database URL.
    attach : StoreAddress, optional
        Open the store a server opened (see :meth:`attach`) instead: create and
        migrate nothing, and refuse a SQLite file other than the server's.
    """

    def __init__(self, url: str, attach: StoreAddress | None = None):
        self.url = url
        self.path = sqlite_file(url)
        self._identity: tuple[int, int] | None = None
        self._mode: int | None = None  # the file's permissions when last checked
        #: This process's id in ``servers`` once :meth:`register` ran (stamped on new runs).
        self.server_id: str | None = None
        self._home = ""
        self._lease_s = 0.0
        try:
            self.engine = _engine(url, create=attach is None)
            if attach is None:
                Base.metadata.create_all(self.engine)
                self._migrate()
        except (SQLAlchemyError, OSError, sqlite3.Error) as exc:
            raise StoreError(_reason(exc)) from None
        #: An idle connection held open while the store is: the last connection to close
        # checkpoints the WAL and deletes it (and the next transaction recreates and syncs
        # it), which was most of a one-row write's time with a connection per transaction
        # (the one kept write connection may be closed: see _check_file). It never writes,
        # so a store made read-only or replaced fails the next transaction as before.
        self._keeper: sqlite3.Connection | None = None
        if attach is not None:
            self._identity = attach.identity
            self._check_file()
        elif self.path is not None:
            st = os.stat(self.path)
            self._identity = (st.st_dev, st.st_ino)
            try:
                self._keeper = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True,
                                               check_same_thread=False)  # fmt: skip
                self._keeper.execute("SELECT count(*) FROM sqlite_master").fetchall()
            except sqlite3.Error as exc:
                raise StoreError(_reason(exc)) from None
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._reads = self.engine if self.path is None else _reader(self.path, url)
        #: Reads that never wait for a lock (see :meth:`public_at_once`).
        self._at_once = None if self.path is None else _reader(self.path, url, 1, timeout_s=0)
        self._direct = None if self.path is None else _Direct.of(self.engine.dialect)

    def address(self) -> StoreAddress | None:
        """How a worker process of this machine opens this store (None for an in-memory
        database, which no other process reaches)."""
        if make_url(self.url).get_backend_name() == "sqlite" and self.path is None:
            return None
        return StoreAddress(self.url, self._identity)

    @classmethod
    def attach(cls, address: StoreAddress) -> RunStore:
        """The store at ``address`` as its server opened it: nothing is created or migrated.

        Raises :class:`StoreError` when it cannot be opened or its file was replaced.

        Examples
        --------
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "runs.sqlite3"
        >>> server = RunStore(f"sqlite:///{path}")
        >>> record = server.create({}, {}, "seed", 6)
        >>> worker = RunStore.attach(server.address())
        >>> worker.mark_running(record.id), worker.finish(record.id, result={"converged": True})
        (True, True)
        >>> server.get(record.id).status
        'succeeded'
        """
        return cls(address.url, attach=address)

    def _migrate(self) -> None:
        """Add what older stores lack (the ``owner``, ``server`` and ``public`` columns; trajectories
        in blocks; the ``servers`` table is made by ``create_all``)."""
        columns = {c["name"] for c in inspect(self.engine).get_columns("runs")}
        for name in ("owner", "server", "public"):
            if name not in columns:
                # the column's type as the table declares it, in this database's words
                kind = _RUNS.c[name].type.compile(dialect=self.engine.dialect)
                with self.engine.begin() as conn:
                    conn.execute(text(f"ALTER TABLE runs ADD COLUMN {name} {kind}"))
        with Session(self.engine) as s:
            old = list(s.scalars(select(Trajectory.run_seq).where(Trajectory.encoding == "npz")))
        for seq in old:  # one run per transaction: a run's table in memory at a time
            with Session(self.engine) as s, s.begin():
                row = s.get(Trajectory, seq)
                if row is None or row.encoding != "npz":
                    continue
                stored = encode_trajectories(decode_npz(row.data))
                row.encoding, row.data = BLOCKED, stored.layout
                s.add_all(
                    TrajectoryBlock(run_seq=seq, column=k, block=b, data=blob)
                    for (k, b), blob in stored.blocks.items()
                )

    @property
    def where(self) -> str:
        """The store for messages: its file, or its URL without a password."""
        if self.path is not None:
            return self.path
        return make_url(self.url).render_as_string(hide_password=True)

    def _check_file(self) -> None:
        if self._identity is None or self.path is None:
            return
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            raise StoreError(f"the database file {self.path} is missing") from None
        except OSError as exc:
            raise StoreError(f"the database file {self.path} cannot be read: {exc}") from None
        if (st.st_dev, st.st_ino) != self._identity:
            raise StoreError(f"the database file {self.path} was replaced")
        if st.st_mode != self._mode:
            # chmod since the kept write connection opened: it would write through a
            # descriptor opened before (the next transaction opens the file anew).
            if self._mode is not None:
                self.engine.dispose()
            self._mode = st.st_mode

    @contextmanager
    def _session(self) -> Iterator[Session]:
        self._check_file()
        try:
            with self._sessions.begin() as session:
                yield session
        except (SQLAlchemyError, OSError, sqlite3.Error) as exc:
            raise StoreError(_reason(exc)) from None

    @contextmanager
    def _read(self) -> Iterator[Connection]:
        """A connection for reading (pooled for a SQLite file), its file checked first."""
        self._check_file()
        try:
            with self._reads.connect() as conn:
                yield conn
        except (SQLAlchemyError, OSError, sqlite3.Error) as exc:
            raise StoreError(_reason(exc)) from None

    @contextmanager
    def _write(self) -> Iterator[Connection]:
        """One transaction on a connection of its own, without the ORM's session."""
        self._check_file()
        try:
            with self.engine.begin() as conn:
                yield conn
        except (SQLAlchemyError, OSError, sqlite3.Error) as exc:
            raise StoreError(_reason(exc)) from None

    @contextmanager
    def _driver(self, engine: Engine) -> Iterator[Any]:
        """The driver's connection from ``engine``'s pool, its file checked first; what
        the block wrote is committed when it ends."""
        self._check_file()
        try:
            dbapi = engine.raw_connection()
            try:
                yield dbapi
                dbapi.commit()
            finally:
                dbapi.close()  # back to the pool, which rolls back what was not committed
        except (SQLAlchemyError, OSError, sqlite3.Error) as exc:
            raise StoreError(_reason(exc), busy=_busy(exc)) from None

    def _public_row(self, engine: Engine, run_id: str, owner: str | None) -> Any:
        """Run ``run_id``'s row ``(public,)`` (of ``owner``, when given), or None: read on
        the driver's connection of ``engine``, a SQLite file's pool."""
        assert self._direct is not None
        statement, values = _by_id(self._direct.public, self._direct.own_public, run_id, owner)
        with self._driver(engine) as dbapi:
            cursor = dbapi.cursor()
            cursor.execute(statement.sql, statement.parameters(values))
            return cursor.fetchone()

    def close(self) -> None:
        if self._keeper is not None:
            self._keeper.close()
            self._keeper = None
        self._reads.dispose()
        if self._at_once is not None:
            self._at_once.dispose()
        self.engine.dispose()

    def ping(self) -> None:
        """Raise :class:`StoreError` unless the database answers."""
        with self._session() as s:
            s.execute(select(1))

    def free_bytes(self) -> int | None:
        """Space left for the database file (None for a server database)."""
        if self.path is None:
            return None
        try:
            st = os.statvfs(os.path.dirname(self.path) or ".")
        except OSError as exc:
            raise StoreError(f"the database's folder cannot be examined: {exc}") from None
        return int(st.f_bavail) * int(st.f_frsize)

    def check(self) -> None:
        """Write a value, read it back in a new transaction and delete it.

        Raises :class:`StoreError` if any of it fails. Concurrent checks write rows of
        their own (a fresh token each), so that they never conflict.
        """
        token = uuid.uuid4().hex
        with self._session() as s:
            s.add(StoreCheck(token=token, checked_at=_now()))
        with self._session() as s:
            got = s.scalar(select(StoreCheck.token).where(StoreCheck.token == token))
            s.execute(delete(StoreCheck).where(StoreCheck.token == token))
        if got != token:
            raise StoreError("a value written to the store did not read back")

    # -- life cycle -------------------------------------------------------------------
    def register(self, data_dir: str, lease_s: float) -> str:
        """Enter this process in ``servers`` with a lease of ``lease_s``; its id.

        ``data_dir`` (with the host name) is the process's home: a later process of
        the same home fails the runs of an earlier one whose pid is gone at once,
        without waiting for its lease to expire.
        """
        self.server_id = uuid.uuid4().hex
        self._home = f"{socket.gethostname()}:{data_dir}"
        self._lease_s = float(lease_s)
        self._enter()
        return self.server_id

    def _enter(self) -> None:
        now = _now()
        with self._session() as s:
            s.add(ServerLease(id=self.server_id, home=self._home, pid=os.getpid(),
                              started_at=now, renewed_at=now, lease_s=self._lease_s,
                              beats=0))  # fmt: skip

    def renew(self) -> bool:
        """Renew this process's lease; False if its row was gone (taken for dead by
        another server, which failed its runs) and had to be entered again."""
        if self.server_id is None:
            return True
        with self._session() as s:
            renewed = s.execute(
                update(ServerLease)
                .where(ServerLease.id == self.server_id)
                .values(renewed_at=_now(), beats=ServerLease.beats + 1)
            ).rowcount
        if not renewed:
            self._enter()
        return bool(renewed)

    def retire(self) -> None:
        """Leave ``servers`` (a clean stop, after this process's runs were finished)."""
        if self.server_id is None:
            return
        with self._session() as s:
            s.execute(delete(ServerLease).where(ServerLease.id == self.server_id))
        self.server_id = None

    def recover_orphans(self) -> int:
        """Fail the runs left queued or running by servers that are gone; how many.

        A server is gone when its lease expired (failed with :data:`LAPSED`), or when
        it is an earlier process of this home whose pid no longer exists, or it has
        no row (a server that stopped, or a store without leases; both failed with
        :data:`INTERRUPTED`). The gone servers' rows are removed.
        """
        now = _now()
        lapsed: list[str] = []
        stopped: list[str] = []
        with self._session() as s:
            for row in s.scalars(select(ServerLease)):
                if row.id == self.server_id:
                    continue
                previous = row.home == self._home and row.pid != os.getpid() and _pid_gone(row.pid)
                expired = _aware(row.renewed_at) + dt.timedelta(seconds=row.lease_s) < now
                if not (previous or expired):
                    continue
                # Removed only if not renewed since it was read: a slow server keeps its runs.
                gone = s.execute(
                    delete(ServerLease).where(
                        ServerLease.id == row.id, ServerLease.beats == row.beats
                    )
                ).rowcount
                if gone:
                    (stopped if previous else lapsed).append(row.id)
            known = select(ServerLease.id)
            count = 0
            for reason, where in (
                (LAPSED, Run.server.in_(lapsed)),
                (INTERRUPTED, Run.server.is_(None) | Run.server.in_(stopped)
                 | Run.server.not_in(known)),
            ):  # fmt: skip
                count += int(
                    s.execute(
                        update(Run)
                        .where(Run.status.in_(ACTIVE), where)
                        .values(
                            status="failed",
                            finished_at=now,
                            error={"kind": "interrupted", "message": reason, "detail": []},
                        )
                    ).rowcount
                    or 0
                )
            return count

    def recover_interrupted(self, reason: str = INTERRUPTED) -> int:
        """Mark every run left queued or running as failed, whichever server runs it
        (for a store that no server uses; servers call :meth:`recover_orphans`)."""
        with self._session() as s:
            result = s.execute(
                update(Run)
                .where(Run.status.in_(ACTIVE))
                .values(
                    status="failed",
                    finished_at=_now(),
                    error={"kind": "interrupted", "message": reason, "detail": []},
                )
            )
            return int(result.rowcount or 0)

    def create(
        self,
        scenario: dict[str, Any],
        options: dict[str, Any],
        name: str,
        n_units: int,
        result: dict[str, Any] | None = None,
        owner: str | None = None,
        running: bool = False,
        run_id: str | None = None,
    ) -> RunRecord:
        """A new queued run, or one already ``running`` (``result`` may hold what is known
        up front), with the id ``run_id`` if given (else a new one)."""
        now = _now()
        values = {
            "id": uuid.uuid4().hex if run_id is None else run_id,
            "status": "running" if running else "queued",
            "created_at": now,
            "started_at": now if running else None,
            "finished_at": None,
            "owner": owner,
            "server": self.server_id,
            "scenario_name": name[:200],
            "n_units": n_units,
            "scenario": scenario,
            "options": options,
            "result": result,
            "error": None,
        }
        # Core statements on the runs table: the ORM's unit of work was most of the
        # server's time per run for these one-row writes.
        if self._direct is not None:
            statement = self._direct.insert_run
            with self._driver(self.engine) as dbapi:
                cursor = dbapi.cursor()
                cursor.execute(statement.sql, statement.parameters(values))
                seq = cursor.lastrowid
        else:
            with self._write() as conn:
                seq = conn.execute(_INSERT_RUN, values).inserted_primary_key[0]
        return RunRecord(seq=int(seq), **values)  # its datetimes are already aware (UTC)

    def mark_running(self, run_id: str) -> bool:
        with self._session() as s:
            result = s.connection().execute(
                update(_RUNS)
                .where(_RUNS.c.id == run_id, _RUNS.c.status == "queued")
                .values(status="running", started_at=_now())
            )
            return bool(result.rowcount)

    def finish(
        self,
        run_id: str,
        *,
        result: dict[str, Any] | None = None,
        error: dict[str, Any] | None = None,
        trajectories: EncodedTrajectories | None = None,
        public: Callable[[RunRecord], bytes] | None = None,
    ) -> bool:
        """Store the outcome of a run; False if the run was deleted meanwhile, or is no
        longer in progress (another server failed it as orphaned).

        ``public`` encodes the finished run as the service answers it
        (:func:`api.schemas.run_json`): it is called with the run as stored, in the same
        transaction, and its bytes are kept beside it (:meth:`public`).
        """
        with self._session() as s:
            conn = s.connection()
            seq = conn.execute(
                select(_RUNS.c.seq).where(_RUNS.c.id == run_id, _RUNS.c.status.in_(ACTIVE))
            ).scalar()
            if seq is None:
                return False
            conn.execute(
                update(_RUNS)
                .where(_RUNS.c.seq == seq)
                .values(status="failed" if error is not None else "succeeded",
                        finished_at=_now(), result=result, error=error)
            )  # fmt: skip
            if trajectories is not None:
                blocks, layouts = TrajectoryBlock.__table__, Trajectory.__table__
                conn.execute(delete(blocks).where(blocks.c.run_seq == seq))
                conn.execute(delete(layouts).where(layouts.c.run_seq == seq))
                conn.execute(
                    insert(layouts).values(run_seq=seq, encoding=BLOCKED, data=trajectories.layout)
                )
                conn.execute(
                    insert(blocks),
                    [{"run_seq": seq, "column": k, "block": b, "data": blob}
                     for (k, b), blob in trajectories.blocks.items()],
                )  # fmt: skip
            if public is not None:
                row = conn.execute(select(*_RECORD).where(_RUNS.c.seq == seq)).first()
                assert row is not None  # updated above, in this transaction
                encoded = public(RunRecord.of(row))
                conn.execute(update(_RUNS).where(_RUNS.c.seq == seq).values(public=encoded))
            return True

    # -- reading ----------------------------------------------------------------------
    def get(self, run_id: str, owner: str | None = None) -> RunRecord | None:
        """The run ``run_id`` (only if ``owner`` owns it, when ``owner`` is given)."""
        with self._read() as conn:
            row = conn.execute(*_by_id(_RUN, _OWN_RUN, run_id, owner)).first()
            return None if row is None else RunRecord.of(row)

    def get_public(self, run_id: str, owner: str | None = None) -> bytes | RunRecord | None:
        """Run ``run_id``'s public JSON as stored when it finished, nothing decoded; else
        (before it finished, or failed without it) its record; None if there is no such
        run (of ``owner``, when given). One transaction.

        Examples
        --------
        >>> import tempfile, pathlib
        >>> store = RunStore(f"sqlite:///{pathlib.Path(tempfile.mkdtemp()) / 'runs.sqlite3'}")
        >>> record = store.create({}, {}, "seed", 6, running=True)
        >>> store.get_public(record.id).status
        'running'
        >>> store.finish(record.id, result={}, public=lambda run: run.status.encode())
        True
        >>> store.get_public(record.id), store.get_public("nothing")
        (b'succeeded', None)
        """
        if self._direct is not None:
            public = self._public_row(self._reads, run_id, owner)
            if public is None or public[0] is not None:
                return None if public is None else bytes(public[0])
            return self.get(run_id, owner)  # finished meanwhile: its record says so
        with self._read() as conn:
            public = conn.execute(*_by_id(_PUBLIC, _OWN_PUBLIC, run_id, owner)).first()
            if public is None or public[0] is not None:
                return None if public is None else bytes(public[0])
            row = conn.execute(*_by_id(_RUN, _OWN_RUN, run_id, owner)).first()
            return None if row is None else RunRecord.of(row)

    def public_at_once(self, run_id: str, owner: str | None = None) -> bytes | None:
        """Run ``run_id``'s public JSON, if the store has it and answers without waiting:
        for an event loop, which must never wait for the database.

        A SQLite file is read on a connection that never waits for a lock (a read in WAL
        mode hardly ever needs one: not while another connection writes). None when the
        read would have waited, when the run has not finished (or there is none), and
        for a server database: then ask :meth:`get_public` from a thread that may wait.
        Raises :class:`StoreError` as the other reads do.

        Examples
        --------
        >>> import tempfile, pathlib
        >>> store = RunStore(f"sqlite:///{pathlib.Path(tempfile.mkdtemp()) / 'runs.sqlite3'}")
        >>> record = store.create({}, {}, "seed", 6, running=True)
        >>> store.public_at_once(record.id) is None
        True
        >>> store.finish(record.id, result={}, public=lambda run: run.status.encode())
        True
        >>> store.public_at_once(record.id), store.public_at_once(record.id, owner="someone")
        (b'succeeded', None)
        """
        if self._at_once is None:
            return None
        try:
            public = self._public_row(self._at_once, run_id, owner)
        except StoreError as exc:
            if exc.busy:
                return None
            raise
        return None if public is None or public[0] is None else bytes(public[0])

    def page(
        self,
        *,
        limit: int,
        offset: int = 0,
        before_seq: int | None = None,
        status: str | None = None,
        owner: str | None = None,
    ) -> tuple[list[RunRecord], int, bool]:
        """Runs newest first: the page, the total count and whether more follow."""
        query = select(Run)
        count = select(func.count()).select_from(Run)
        if owner is not None:
            query = query.where(Run.owner == owner)
            count = count.where(Run.owner == owner)
        if status is not None:
            query = query.where(Run.status == status)
            count = count.where(Run.status == status)
        if before_seq is not None:
            query = query.where(Run.seq < before_seq)
        query = query.order_by(Run.seq.desc()).offset(offset).limit(limit + 1)
        with self._session() as s:
            rows = list(s.scalars(query))
            total = int(s.scalar(count) or 0)
        more = len(rows) > limit
        return [RunRecord.of(r) for r in rows[:limit]], total, more

    def trajectory_layout(self, run_id: str) -> tuple[int, bytes] | None:
        """The run's ``seq`` and its trajectories' layout (None if it has none)."""
        with self._read() as s:
            row = s.execute(
                select(Trajectory.run_seq, Trajectory.data)
                .join(Run, Run.seq == Trajectory.run_seq)
                .where(Run.id == run_id, Trajectory.encoding == BLOCKED)
            ).first()
            return None if row is None else (int(row[0]), row[1])

    def trajectory_block(self, seq: int, block: int, columns: list[int]) -> dict[int, bytes]:
        """One block of rows of these columns; :class:`StoreError` if the run was deleted."""
        with self._read() as s:
            rows = s.execute(
                select(TrajectoryBlock.column, TrajectoryBlock.data).where(
                    TrajectoryBlock.run_seq == seq,
                    TrajectoryBlock.block == block,
                    TrajectoryBlock.column.in_(columns),
                )
            ).all()
        found = {int(k): data for k, data in rows}
        if len(found) != len(set(columns)):
            raise StoreError("the run's trajectories were deleted while they were read")
        return found

    def plot(self, run_id: str, kind: str) -> bytes | None:
        with self._read() as s:
            return s.scalar(
                select(Plot.png)
                .join(Run, Run.seq == Plot.run_seq)
                .where(Run.id == run_id, Plot.kind == kind)
            )

    def save_plot(self, run_id: str, kind: str, png: bytes) -> None:
        with self._session() as s:
            seq = s.scalar(select(Run.seq).where(Run.id == run_id))
            if seq is not None:
                s.merge(Plot(run_seq=seq, kind=kind, png=png))

    def delete(self, run_id: str, owner: str | None = None) -> bool:
        query = select(Run.seq).where(Run.id == run_id)
        if owner is not None:
            query = query.where(Run.owner == owner)
        with self._session() as s:
            seq = s.scalar(query)
            if seq is None:
                return False
            s.execute(delete(Plot).where(Plot.run_seq == seq))
            s.execute(delete(TrajectoryBlock).where(TrajectoryBlock.run_seq == seq))
            s.execute(delete(Trajectory).where(Trajectory.run_seq == seq))
            s.execute(delete(Run).where(Run.seq == seq))
            return True

    def counts(self) -> dict[str, int]:
        """Row counts of the three tables (for monitoring and tests)."""
        with self._session() as s:
            return {
                table.__tablename__: int(s.scalar(select(func.count()).select_from(table)) or 0)
                for table in (Run, Trajectory, Plot)
            }
