"""Command-line helpers: config errors that name the field, one-line errors of the console scripts,
optional dependencies that name their extra, and one third-party import notice kept off the scripts.

draccus turns the ValueError that ``CotConfig.__post_init__`` (or ``PointMazeEnvConfig``'s) raises into
"Couldn't instantiate class CotConfig using the given arguments." and drops its message.
:func:`surface_config_errors` appends the message (the field and its valid range) to that line, only when
the refused value was refused by this package's code; every other config's errors print as before. It is
installed by the ``lerobot_policy_cot`` module that LeRobot's plugin discovery imports.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
from collections.abc import Callable
from typing import Any


def raised_by_this_package(error: BaseException) -> bool:
    """Whether ``error`` was raised inside ``lerobot_cot`` (its innermost frame is ours)."""
    tb = error.__traceback__
    module = None
    while tb is not None:
        module = tb.tb_frame.f_globals.get("__name__", "")
        tb = tb.tb_next
    return bool(module) and module.startswith("lerobot_cot.")


def surface_config_errors() -> None:
    from draccus.utils import DecodingError, ParsingError

    if getattr(ParsingError, "_cot_shows_cause", False):
        return

    def __str__(self: Exception) -> str:  # noqa: N807
        text = Exception.__str__(self)
        cause = self.__cause__
        if (
            isinstance(cause, ValueError)
            and not isinstance(cause, ParsingError)
            and str(cause)
            and raised_by_this_package(cause)
        ):
            return f"{text} {cause}"
        return text

    # DecodingError formats its own message; only plain ParsingErrors drop the cause.
    assert "__str__" in vars(DecodingError)
    ParsingError.__str__ = __str__
    ParsingError._cot_shows_cause = True


# What a user's mistake raises in the console scripts: a missing or wrong file or folder, an existing
# output folder, a bad value, a checkpoint that does not fit the env. Anything else is a bug and keeps its
# traceback.
class MissingExtraError(ImportError):
    """An optional dependency of this package is not installed; the message names the extra."""


USER_ERRORS: tuple[type[BaseException], ...] = (
    FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError, ValueError,
    MissingExtraError,
)  # fmt: skip


def make_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """The argument parser of a console script (its errors, like ours, are one line and status 2)."""
    return argparse.ArgumentParser(prog=prog, description=description)


def quiet_adroit_notice() -> None:
    """Drop Gymnasium-Robotics' notice about the Adroit hand envs' reward functions before it is imported.

    gymnasium-robotics 1.2.1-1.4.2 print it to stderr on import (from ``farama_notifications``), and the
    maze tools import it for PointMaze, so every run printed a notice about envs it never builds. Only
    that one entry is removed, and only in this process; other notices and every warning stay as they are.
    """
    try:
        from farama_notifications import notifications
    except ImportError:  # not installed: gymnasium-robotics prints nothing either
        return
    by_version = notifications.get("gymnasium_robotics")
    if isinstance(by_version, dict):
        for version in [v for v, text in by_version.items() if "Adroit" in str(text) and "reward" in str(text)]:
            del by_version[version]


def one_line_errors(prog: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorate a console script's ``main``: a user error prints ``<prog>: error: <message>`` on one line
    and exits with status 2 (as argparse does); ``LEROBOT_COT_TRACEBACK=1`` shows the traceback instead.
    The script also runs without Gymnasium-Robotics' Adroit notice (:func:`quiet_adroit_notice`)."""

    def wrap(main: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(main)
        def run(*args: Any, **kwargs: Any) -> Any:
            quiet_adroit_notice()  # every console script of this package: the notice is not ours to show
            try:
                return main(*args, **kwargs)
            except USER_ERRORS as e:
                if os.environ.get("LEROBOT_COT_TRACEBACK"):
                    raise
                message = " ".join(str(e).split()) or type(e).__name__
                print(f"{prog}: error: {message}", file=sys.stderr)
                raise SystemExit(2) from None

        return run

    return wrap


def require(module: str, extra: str, what: str) -> Any:
    """``import module``, or a :class:`MissingExtraError` saying which extra of ``lerobot_policy_cot``
    installs it (``what`` says what needs it)."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise MissingExtraError(
            f"{what} needs {module.split('.')[0]!r}, from the {extra!r} extra: "
            f"pip install 'lerobot_policy_cot[{extra}]'"
        ) from e

