"""The command line: ``patchvote SUBCOMMAND`` (also ``python -m patchvote``). Thin: it parses, calls the
library and prints. Errors of the PatchvoteError family are printed without a traceback (exit 2)."""
from __future__ import annotations

import argparse
import sys

from patchvote import __version__
from patchvote.errors import PatchvoteError


def _int_list(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{text}'") from None


# Each command: a function adding its parser to ``sub``; its ``run`` imports what it needs lazily.
COMMANDS: list = []


def command(fn):
    COMMANDS.append(fn)
    return fn


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="patchvote", description="6D pose estimation by patch-level 3D Hough voting (3DPVNet).")
    parser.add_argument("--version", action="version", version=f"patchvote {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except PatchvoteError as e:
        print(f"patchvote {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"patchvote {args.command}: interrupted", file=sys.stderr)
        return 130
