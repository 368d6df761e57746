"""Safe file output for programs built on the package: checked before any work, written atomically.

The package's commands write through these, so a planner or script that writes results the same way
gives its users the same promises: an output is checked before the work starts (its directory exists,
its extension fits, it is none of the inputs), written to a temporary file beside it and renamed into
place, so a failed run leaves nothing half-written and an interrupted one leaves the old file as it was;
replacing a file writes through a symbolic link and keeps the file's mode.
"""

from __future__ import annotations

from ._io import atomic_path, atomic_write_bytes, atomic_write_text, check_output, same_file

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "check_output", "same_file"]
