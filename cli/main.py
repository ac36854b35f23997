"""``vidnerf``: the one console command. Thin: parse arguments, call one pipeline function, print the result.

Bad input raised as :class:`geometry.InputError` (or a missing file) becomes one line on stderr and exit 2.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys

from cli import runs, studies
from geometry.errors import InputError, Interrupted, RunError

EXIT_RUN_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vidnerf",
        description="Neural radiance fields from monocular video and posed images, fast on a CPU.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for register in studies.REGISTRY + runs.REGISTRY:
        register(sub)
    return parser


def _raise_interrupted(signum, frame) -> None:
    raise Interrupted(signal.Signals(signum).name)


# pycolmap installs glog's failure-signal handler when it is imported (a stack trace and an abort on SIGTERM, no
# cleanup): the commands that use it import it before ours are installed, so ours replace it.
USES_PYCOLMAP = ("ingest", "demo")


@contextlib.contextmanager
def _signals_interrupt(command: str):
    """SIGTERM and SIGHUP raise :class:`Interrupted` where the program is, as Ctrl-C does, so every command's
    cleanup runs (staged folders removed, a training checkpoint saved); the previous handlers come back after."""
    if command in USES_PYCOLMAP:
        import pycolmap  # noqa: F401
    previous = {s: signal.signal(s, _raise_interrupted) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with _signals_interrupt(args.command):
            message = args.run(args)
    except InputError as error:
        print(f"vidnerf {args.command}: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError) as error:
        print(f"vidnerf {args.command}: error: {error.strerror or error}: {error.filename}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RunError as error:
        print(f"vidnerf {args.command}: error: {error}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except KeyboardInterrupt as error:
        print(f"vidnerf {args.command}: interrupted: {error or 'Ctrl-C'}; nothing half-written was left",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    if message:
        print(message)
    return 0


if __name__ == "__main__":
    sys.exit(main())
