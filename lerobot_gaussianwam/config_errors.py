"""The error a config (a policy's, the teacher's) raises for a setting it cannot take.

Not a ValueError on purpose: while draccus builds a config from the command line it
catches ValueError and TypeError from ``__post_init__`` and prints only "Couldn't
instantiate class ... using the given arguments"; the message of any other
exception reaches the user (``error: `policy`: ... <the reason>``).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator


class ConfigError(Exception):
    """A setting that cannot train or run; the message names the field."""


class MissingPackage(ImportError):
    """An optional package a chosen setting needs is not installed; the message says how to install it."""


class UnavailableSetup(RuntimeError):
    """Something installed apart from the package (a simulator's package or assets) that a chosen
    setting needs is missing; the message says what to install."""


@contextlib.contextmanager
def reported_config_errors() -> Iterator[None]:
    """Turn the ValueErrors of a config's checks (its own or its base's) into ConfigError."""
    try:
        yield
    except ValueError as error:
        raise ConfigError(str(error)) from error


def check_number(
    name: str,
    value,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
    integer: bool = False,
) -> None:
    """Raise a ValueError naming ``name`` unless ``value`` is a finite number within
    ``[low, high]`` (``low_open`` / ``high_open`` exclude the ends; None leaves a side open),
    and an integer where ``integer`` says so. NaN passes no comparison, so a plain
    ``value < 0`` test would take it: this is the one place such settings are checked."""
    bounds = []
    if low is not None:
        bounds.append(f"{'>' if low_open else '>='} {low:g}")
    if high is not None:
        bounds.append(f"{'<' if high_open else '<='} {high:g}")
    wanted = f"{name} must be {'an integer' if integer else 'a finite number'}" + (
        f" {' and '.join(bounds)}" if bounds else ""
    )
    if isinstance(value, bool) or not isinstance(value, int | float) or (integer and not isinstance(value, int)):
        raise ValueError(f"{wanted}, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{wanted}, got {value}")
    if low is not None and (value <= low if low_open else value < low):
        raise ValueError(f"{wanted}, got {value}")
    if high is not None and (value >= high if high_open else value > high):
        raise ValueError(f"{wanted}, got {value}")


def check_device(name: str, device: str) -> None:
    """Raise a ValueError naming ``name`` unless ``device`` is a torch device this machine has."""
    import torch

    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ValueError(f"{name}={device!r} is not a torch device ({error})") from None
    if parsed.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"{name}={device}, but this machine has no CUDA GPU that torch can use: pass {name}=cpu")
        if parsed.index is not None and parsed.index >= count:
            raise ValueError(f"{name}={device}, but this machine has {count} CUDA GPU(s) (cuda:0..cuda:{count - 1})")
    elif parsed.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"{name}={device}, but torch's MPS backend is not available here: pass {name}=cpu")
    elif parsed.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"{name}={device}: the package runs on cpu, cuda or mps")
