"""The one exception type for mistakes a user can fix.

The CLI catches it once and turns it into a one-line message and a non-zero exit; anything else
is a bug and keeps its traceback (shown with ``--debug``). Messages name settings as the
library knows them, in backticks (`duration_s`, `out`); ``for_cli`` shows them as the flags
that set them (``--duration``, ``--out``), so one message serves both audiences.
"""

from __future__ import annotations

import re

_NAMED = re.compile(r"`([A-Za-z_][\w.]*)`")


class UserError(Exception):
    """Bad input: the message says what is wrong and what to do."""

    def for_cli(self, flags: dict[str, str]) -> str:
        """The message with each backticked setting shown as its flag in ``flags`` (setting →
        flag), or as its plain name where no flag sets it."""
        return _NAMED.sub(lambda m: flags.get(m.group(1), m.group(1)), str(self))
