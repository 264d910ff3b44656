"""What the command-line modules share: exit statuses, argument types, output checks.

It imports no other ``dmcd.cli`` module, so the package's imports run one way:
``main`` -> ``simulate``, ``run``, ``sim``; ``ctl`` -> ``ctl_commands``; all of them -> ``common``.
"""

from __future__ import annotations

import argparse
import math
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Final

from dmcd.errors import ConfigError

if TYPE_CHECKING:
    from dmcd.schema import Config

EXIT_OK: Final = 0
EXIT_FAILURE: Final = 1
EXIT_USAGE: Final = 2

PLOT_SUFFIXES: Final = (".png", ".svg", ".pdf")

NEGATIVE_NUMBER: Final = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")
"""A negative number as a user writes it, exponent included: a value, never an option."""


def finite_float(text: str) -> float:
    """An argparse type: a finite float (argparse prefixes errors with the option's name)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def add_config_options(parser: argparse.ArgumentParser, example: str | None = None) -> None:
    """``--config FILE`` and ``--set KEY=VALUE`` (into ``overrides``), as every command that
    reads a configuration takes them; ``example``: an override the help shows."""
    parser.add_argument("--config", type=Path, metavar="FILE", help="YAML configuration file")
    text = "override a configuration value by its dotted path (repeatable)"
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE",
                        help=f"{text}, e.g. --set {example}" if example else text)  # fmt: skip


def exit_status(exc: SystemExit) -> int:
    """The integer status argparse meant by a SystemExit."""
    code = exc.code
    if code is None:
        return EXIT_OK
    return code if isinstance(code, int) else EXIT_USAGE


def check_output(option: str, path: Path | None, suffixes: Iterable[str] = ()) -> None:
    """Reject an output path that cannot be written (ConfigError naming ``option``), before
    any work is done; ``None`` (the option not given) passes."""
    if path is None:
        return
    allowed = tuple(suffixes)
    if allowed and path.suffix.lower() not in allowed:
        raise ConfigError(f"{option} must end in {', '.join(allowed)}, got {str(path)!r}")
    if path.is_dir():
        raise ConfigError(f"{option} {str(path)!r} is a directory")
    parent = path.parent
    if not parent.is_dir():
        raise ConfigError(f"{option} {str(path)!r}: directory {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"{option} {str(path)!r}: directory {str(parent)!r} is not writable")


def load_config(path: Path | None, overrides: list[str]) -> Config:
    """The configuration: the file (or the built-in defaults) with the overrides applied."""
    # imported here: dmcctl, which never reads a configuration, starts without them
    from dmcd.config import apply_overrides, load_yaml
    from dmcd.schema import Config

    if path is not None and _lists_axes(path):  # a machine: these commands run one axis
        from dmcd.machine_config import load_machine, single_axis

        return single_axis(load_machine(path, overrides))
    config = load_yaml(Config, path) if path is not None else Config()
    return apply_overrides(config, overrides) if overrides else config


def _lists_axes(path: Path) -> bool:
    """The file's top level has ``axes:`` (read leniently: the loader reports errors)."""
    import yaml

    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return False
    return isinstance(doc, dict) and "axes" in doc
