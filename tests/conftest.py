"""Shared fixtures. Real files written by others live in ../shared/data (relative to the repo);
tests that need them skip cleanly when that folder is absent (docs/dev/testing.md lists them
and the sibling tests that check the same decoder paths on input they build themselves).

A test parametrized over real files takes them from the marker ``shared_files`` instead of
``parametrize``: the files (a fixed list, or a function of the data folder that discovers them)
when ../shared/data is there, one skipped case when it is not (the test cannot know the files
without the folder)::

    @pytest.mark.shared_files("name", ["a.asc", "b.blf"])
    @pytest.mark.shared_files("src", lambda data: sorted(data.glob("ubx/*/*.log")), ids=str)
"""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
ABSENT = f"{SHARED_DATA} not present (real third-party files are not part of the project)"


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "shared_files(argnames, values, **parametrize_kwargs): parametrize over real files "
                   "of ../shared/data (values: a list, or a function of the data folder); one skipped "
                   "case when the folder is absent")


def pytest_generate_tests(metafunc):
    marker = metafunc.definition.get_closest_marker("shared_files")
    if marker is None:
        return
    argnames, values = marker.args
    if SHARED_DATA.is_dir():
        metafunc.parametrize(argnames, values(SHARED_DATA) if callable(values) else values, **marker.kwargs)
        return
    names = [a.strip() for a in argnames.split(",")] if isinstance(argnames, str) else list(argnames)
    metafunc.parametrize(argnames, [pytest.param(*[None] * len(names), marks=pytest.mark.skip(reason=ABSENT),
                                                 id="shared-data-absent")])


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(ABSENT)
    return SHARED_DATA


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT
