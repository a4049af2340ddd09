"""User-facing errors: one line, exit code 2, no traceback."""

from __future__ import annotations

import contextlib
import sys

from dpm_core.scene import SceneError


class UserError(ValueError):
    """Bad input (a file, a field, a config value); the message names it."""


@contextlib.contextmanager
def exit_on_user_error():
    """Turn bad-input exceptions into ``error: <message>`` on stderr and exit 2."""
    try:
        yield
    except (UserError, SceneError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
