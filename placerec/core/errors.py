"""User-facing errors.

Every error a user can cause (bad manifest, missing image, mismatched index, ...) is a
:class:`PlacerecError` whose message is one line naming the file and the fix. The CLI
prints it to stderr and exits with status 1 (2 for an :class:`OptionError`), without a traceback.
"""

import os


class PlacerecError(Exception):
    """An error caused by the user's input; its message says what to do."""


class OptionError(PlacerecError):
    """A bad command-line option value (``--k 0``, ``--size -5``): the CLI exits with status 2, as for
    any other malformed command line, instead of 1 (bad data)."""


def one_line(message: str) -> str:
    """The user-facing line of an error message.

    A DataLoader re-raises a worker's exception as ``Caught X in DataLoader worker process N.
    Original Traceback ...``; the original message is its last line.
    """
    lines = [ln.strip() for ln in str(message).strip().splitlines() if ln.strip()]
    if not lines:
        return "unknown error"
    if len(lines) > 1 and lines[0].startswith("Caught "):
        last = lines[-1]
        for prefix in ("placerec.core.errors.PlacerecError: ", "PlacerecError: "):
            if last.startswith(prefix):
                return last[len(prefix):]
        return last
    return " ".join(lines)


def os_error_line(e: OSError) -> str:
    """One line for a failed file operation (disk full, permission, missing folder)."""
    what = e.strerror or type(e).__name__
    where = os.fsdecode(e.filename) if isinstance(e.filename, (str, bytes)) else "writing the output"
    hint = {28: "free disk space and run again", 27: "the file system refused a file this large; free space or "
            "raise the limit", 13: "check the folder's permissions", 30: "write to a writable folder"}.get(
        e.errno or 0, "check the path and the disk")
    return f"{where}: {what}; {hint}"
