"""Shared fixtures.

``shared_data_dir`` is the folder of real recordings, ``<shared>/data/pnp-piml``, with ``<shared>`` the
``shared`` folder beside the repository (``Path(__file__).parents[1].parent / "shared"``) or the value of
the environment variable ``PIML_SHARED_DIR``. Tests that use it are skipped, with the path they looked
at, when it is absent; the data are never copied into the repository.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

_RECORDINGS = ("rightdown.mat", "leftdown.mat")


def _shared_dir() -> Path:
    env = os.environ.get("PIML_SHARED_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def shared_data_dir() -> Path:
    """The folder holding ``rightdown.mat``, ``leftdown.mat`` and the paper's reference CSVs."""
    data = _shared_dir() / "data" / "pnp-piml"
    missing = [name for name in _RECORDINGS if not (data / name).is_file()]
    if missing:
        pytest.skip(
            f"real recordings not found: {', '.join(missing)} missing in `{data}` "
            "(set PIML_SHARED_DIR to the folder that holds data/pnp-piml)"
        )
    return data
