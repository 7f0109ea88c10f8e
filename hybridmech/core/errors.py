"""The one exception type for mistakes a user can fix.

The CLI catches it once and turns it into a one-line message and a non-zero exit; anything else
is a bug and keeps its traceback (shown with ``--debug``).
"""


class UserError(Exception):
    """Bad input: the message says what is wrong and what to do."""
