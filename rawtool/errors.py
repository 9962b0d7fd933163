"""The one user-facing error type.

Expected failures (bad input, a stage run before its inputs exist) raise `RawtoolError`;
the CLI prints its message as one line on stderr and exits with `exit_code` (2), without a
traceback. Anything else is a bug and keeps its traceback.
"""


class RawtoolError(Exception):
    """An expected failure: `message` names the file and the fix."""

    exit_code = 2

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message
