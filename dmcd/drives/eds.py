"""Where the EPOS3 electronic data sheet lives, and the object dictionary it gives a node.

The same file (``eds/epos3.eds``, packaged as ``dmcd/data/epos3.eds``) describes the drive
to both the CANopen master and the simulated drive, so the two cannot disagree on an
index, a data type or a default.
"""

from __future__ import annotations

import importlib.resources
import pathlib

import canopen

from dmcd.errors import ConfigError

EDS_NAME = "epos3.eds"
_REPO_EDS = pathlib.Path(__file__).resolve().parents[2] / "eds" / EDS_NAME


def eds_path() -> pathlib.Path:
    """The EPOS3 EDS: the copy packaged with dmcd, else the source tree's ``eds/`` file.

    The packaged copy is what an installed dmcd carries; the fallback keeps a checkout
    working when the package data was not installed. Raises ``FileNotFoundError`` naming
    both places if neither exists.
    """
    packaged = importlib.resources.files("dmcd").joinpath("data", EDS_NAME)
    if isinstance(packaged, pathlib.Path) and packaged.is_file():
        return packaged
    if _REPO_EDS.is_file():
        return _REPO_EDS
    raise FileNotFoundError(f"EPOS3 EDS not found: neither {packaged} nor {_REPO_EDS} exists")


def load_od(node_id: int) -> canopen.ObjectDictionary:
    """The EPOS3 object dictionary for ``node_id`` (1..127), ``$NODEID`` COB-IDs resolved.

    canopen resolves ``$NODEID+0x180`` only when the node id is known at parse time, so
    every node gets its own dictionary. The path goes in as ``str``: canopen picks the
    parser from the suffix with ``str.rfind`` and does not accept a ``pathlib.Path``.
    """
    if type(node_id) is not int or not 1 <= node_id <= 127:
        raise ConfigError(f"CANopen node id must be an integer in 1..127, got {node_id!r}")
    od: canopen.ObjectDictionary = canopen.import_od(str(eds_path()), node_id)
    return od
