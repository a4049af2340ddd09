"""User-facing errors: one line, exit code 2, no traceback."""

from __future__ import annotations

import contextlib
import sys

from dpm_core.errors import InputError


class UserError(InputError):
    """Bad input of a stage (a config value, a missing input); the message names it."""


@contextlib.contextmanager
def exit_on_user_error():
    """Turn bad-input exceptions into ``error: <message>`` on stderr and exit 2."""
    try:
        yield
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
