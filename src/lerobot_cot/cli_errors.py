"""Make lerobot-train / lerobot-eval show *why* a ``--policy.<field>=...`` value was refused.

draccus turns the ValueError that ``CotConfig.__post_init__`` raises into "Couldn't instantiate class
CotConfig using the given arguments." and drops its message. This appends the message (the field and
its valid range) to that line. It only changes how the error is printed, and is installed by the
``lerobot_policy_cot`` module that LeRobot's plugin discovery imports, i.e. for the command-line tools.
"""

from __future__ import annotations


def surface_config_errors() -> None:
    from draccus.utils import DecodingError, ParsingError

    if getattr(ParsingError, "_cot_shows_cause", False):
        return

    def __str__(self: Exception) -> str:  # noqa: N807
        text = Exception.__str__(self)
        cause = self.__cause__
        if isinstance(cause, ValueError) and not isinstance(cause, ParsingError) and str(cause):
            return f"{text} {cause}"
        return text

    # DecodingError formats its own message; only plain ParsingErrors drop the cause.
    assert "__str__" in vars(DecodingError)
    ParsingError.__str__ = __str__
    ParsingError._cot_shows_cause = True
