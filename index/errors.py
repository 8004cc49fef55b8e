"""Errors of the place database; each message names the database and what was expected."""

from __future__ import annotations


class DatabaseError(Exception):
    """Base of every place-database error."""


class DatabaseNotFoundError(DatabaseError, FileNotFoundError):
    """No place database at the given path."""


class DatabaseExistsError(DatabaseError, FileExistsError):
    """A place database (or another non-empty folder) is already at the path given to `create`."""


class EncoderMismatchError(DatabaseError):
    """The database was built by another encoder (name, version or config hash differ)."""


class RankingMismatchError(DatabaseError):
    """A build asked to continue a database with the other ranking (re-ranked or cosine alone)."""


class WriterBusyError(DatabaseError):
    """Another process or object holds the database's writer lock."""


class ReadOnlyError(DatabaseError):
    """A write on a database opened for reading."""


class PlaceError(DatabaseError, ValueError):
    """A place that cannot be stored as given: duplicate (session, frame), bad vector, unknown id."""
