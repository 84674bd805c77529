"""User-facing errors.

Every error a user can cause (bad manifest, missing image, mismatched index, ...) is a
:class:`PlacerecError` whose message is one line naming the file and the fix. The CLI
prints it to stderr and exits with status 1, without a traceback.
"""


class PlacerecError(Exception):
    """An error caused by the user's input; its message says what to do."""
