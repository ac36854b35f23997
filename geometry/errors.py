"""The one exception type for bad user input, shared by every layer.

Library code raises :class:`InputError` with a one-line message that says what was wrong and what to do;
only ``cli`` turns it into a printed line and a non-zero exit.
"""


class InputError(ValueError):
    """Input that cannot be used as given (bad camera, bad file, bad flag value)."""


class RunError(RuntimeError):
    """A run that cannot go on as asked (diverged loss, unusable checkpoint); the message says what to do."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C or a termination signal (SIGTERM, SIGHUP), raised where the program was so cleanup runs; the
    message says what was kept."""


def require_choice(flag: str, value, choices) -> None:
    """InputError naming ``flag`` and its ``choices`` unless ``value`` is one of them."""
    if value not in choices:
        raise InputError(f"{flag} must be one of {', '.join(map(str, choices))}, got {value!r}")
