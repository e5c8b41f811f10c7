"""The errors a user can fix: one small hierarchy, shown at the CLI as one line.

Every error nerfrpn-jax raises for bad input, a bad config or an unusable output path is a
`NerfRpnError`. The top-level command line (`nerfrpn_jax.cli`) prints it as
``nerfrpn <command>: <message>`` and exits with its `exit_code` (2 unless a subclass says
otherwise); ``--debug`` or ``NERFRPN_DEBUG=1`` shows the traceback instead. Anything else that
escapes is a bug and keeps its traceback.

Messages name the file, key, option or shape at fault and say what was expected and what was
found. Subclasses also derive from the built-in type that fits (ValueError, FileNotFoundError,
OSError, RuntimeError), so callers that catch those keep working.

This module imports nothing from the package, so every layer may raise these.
"""

from __future__ import annotations

import contextlib
import functools

EXIT_USER_ERROR = 2
EXIT_DIVERGED = 3
EXIT_INTERRUPTED = 130


class NerfRpnError(Exception):
    """Base class: an error the user can fix. `exit_code` is the CLI's exit status."""

    exit_code = EXIT_USER_ERROR


class InputError(NerfRpnError, ValueError):
    """A file, array or option the user gave is unreadable, malformed or inconsistent."""


class MissingInputError(InputError, FileNotFoundError):
    """A file or folder the user named (or one it implies) does not exist."""


class ConfigError(InputError):
    """A config file, preset or override is invalid."""


class OutputError(NerfRpnError, OSError):
    """An output path cannot be written, or holds another run's results (no --overwrite)."""


class DivergedError(NerfRpnError, RuntimeError):
    """Training stopped because its losses stayed non-finite."""

    exit_code = EXIT_DIVERGED


@contextlib.contextmanager
def user_errors():
    """Turns the library's ValueErrors about the user's input (their messages name the file,
    key or value) into `InputError`s, for the body of a CLI command."""
    try:
        yield
    except ValueError as e:
        if isinstance(e, NerfRpnError):
            raise
        raise InputError(str(e)) from e


def command(func):
    """Decorates a CLI command function so that its body runs under `user_errors`."""

    @functools.wraps(func)
    def run(*args, **kwargs):
        with user_errors():
            return func(*args, **kwargs)

    return run
