"""``dmcctl``: the client of the dmcd daemon's control socket — not functional in this release.

The daemon and its socket come in a later release. Until then every command is refused
with exit status 2 and a message saying so, rather than pretending to do something.
"""

from __future__ import annotations

import argparse
import sys

from dmcd import __version__

EXIT_UNAVAILABLE = 2

UNAVAILABLE = (
    f"dmcctl: the dmcd daemon is not available in dmcd {__version__}: there is no daemon "
    "and no control socket to talk to yet. This release has the trajectory planner only; "
    "try 'dmcd plan --help'."
)


def build_parser() -> argparse.ArgumentParser:
    """The dmcctl parser: --version and --help only; commands are reserved."""
    parser = argparse.ArgumentParser(
        prog="dmcctl",
        description=(
            "Client for the dmcd daemon's control socket. NOT FUNCTIONAL in this release: "
            f"dmcd {__version__} has no daemon, so every command is refused (exit 2). "
            "Only --version and --help work. For trajectory planning use 'dmcd plan'."
        ),
    )
    parser.add_argument("--version", action="version", version=f"dmcctl {__version__}")
    parser.add_argument(
        "command", nargs="*", help="reserved for the daemon's commands; none exist yet"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``dmcctl``: answer --version/--help, refuse everything else (2)."""
    try:
        build_parser().parse_known_args(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else EXIT_UNAVAILABLE
    print(UNAVAILABLE, file=sys.stderr)
    return EXIT_UNAVAILABLE


if __name__ == "__main__":
    raise SystemExit(main())
