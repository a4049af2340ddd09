"""Library errors for bad input data.

Every error a user can cause with a file or a value is an :class:`InputError` whose message is
one line naming the file and the field (key path, column, channel) and what was expected, e.g.
``room.yaml: shapes[3].radius: must be > 0, got -1``. ``pipeline`` turns them into
``error: <message>`` and exit code 2; a notebook gets the exception.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input data; the message is one line naming the file and the field."""


class ArtifactError(InputError):
    """A damaged, truncated, missing or mismatched artifact file (EXR, Parquet, checkpoint)."""
