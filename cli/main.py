"""``vidnerf``: the one console command. Thin: parse arguments, call one pipeline function, print the result.

Bad input raised as :class:`geometry.InputError` (or a missing file) becomes one line on stderr and exit 2.
"""

from __future__ import annotations

import argparse
import sys

from cli import commands
from geometry.errors import InputError, RunError

EXIT_RUN_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vidnerf",
        description="Neural radiance fields from monocular video and posed images, fast on a CPU.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for register in commands.REGISTRY:
        register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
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
    except KeyboardInterrupt:
        saved = " (checkpoint saved; continue with --resume)" if args.command == "train" else ""
        print(f"vidnerf {args.command}: interrupted{saved}", file=sys.stderr)
        return EXIT_INTERRUPTED
    if message:
        print(message)
    return 0


if __name__ == "__main__":
    sys.exit(main())
