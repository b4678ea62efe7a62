"""Files in and out, as hostile input requires: inputs opened without blocking on special files
(:mod:`.input`), outputs written atomically (:mod:`.output`).  Standard library only."""

from .input import NotARegularFile, file_kind, identity, open_regular, read_regular
from .output import OutputError, atomic_file, remove_in_flight, write_atomic, write_target, write_text_atomic

__all__ = ["NotARegularFile", "file_kind", "identity", "open_regular", "read_regular", "OutputError", "atomic_file", "remove_in_flight",
           "write_atomic", "write_target", "write_text_atomic"]
