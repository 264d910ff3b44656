"""Session-wide test set-up."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest


@pytest.fixture(autouse=True, scope="session")
def _state_home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """The flight recordings of every daemon a test starts (subprocesses inherit the
    environment) go to a temporary directory, not the user's ~/.local/state/dmcd."""
    names = ("XDG_STATE_HOME", "STATE_DIRECTORY")
    saved = {name: os.environ.get(name) for name in names}
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("xdg-state"))
    os.environ.pop("STATE_DIRECTORY", None)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
