"""lidarplace.index: the place database (FAISS or Milvus vectors, SQLite metadata, exact re-ranking) and building
it from sequences."""

from lidarplace.index.database import Match, PlaceDatabase
from lidarplace.index.errors import (
    DatabaseError,
    DatabaseExistsError,
    DatabaseNotFoundError,
    EncoderMismatchError,
    PlaceError,
    ReadOnlyError,
    WriterBusyError,
)
from lidarplace.index.store import Place, PlaceFilter

__all__ = [
    "DatabaseError", "DatabaseExistsError", "DatabaseNotFoundError", "EncoderMismatchError", "Match", "Place",
    "PlaceDatabase", "PlaceError", "PlaceFilter", "ReadOnlyError", "WriterBusyError",
]
