"""Fixtures shared by the memvla tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two recorded demos and their DynaMem cache (``mvhelpers.make_dataset``), built once per test module."""
    from mvhelpers import make_dataset

    return make_dataset(tmp_path_factory.mktemp("mv"), "dynamem")
