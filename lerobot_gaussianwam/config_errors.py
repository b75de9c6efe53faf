"""The error a config (a policy's, the teacher's) raises for a setting it cannot take.

Not a ValueError on purpose: while draccus builds a config from the command line it
catches ValueError and TypeError from ``__post_init__`` and prints only "Couldn't
instantiate class ... using the given arguments"; the message of any other
exception reaches the user (``error: `policy`: ... <the reason>``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


class ConfigError(Exception):
    """A setting that cannot train or run; the message names the field."""


@contextlib.contextmanager
def reported_config_errors() -> Iterator[None]:
    """Turn the ValueErrors of a config's checks (its own or its base's) into ConfigError."""
    try:
        yield
    except ValueError as error:
        raise ConfigError(str(error)) from error
