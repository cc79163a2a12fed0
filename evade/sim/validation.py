"""Error messages shared by the simulator's two validators (the scenario sections and its
``[sensors]`` section): an unknown key with a did-you-mean and the keys that are known."""

from __future__ import annotations

import difflib
from typing import Iterable

from evade.errors import ConfigError


def did_you_mean(key: str, candidates: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``candidates``, or an empty string."""
    close = difflib.get_close_matches(key, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def unknown_key(where: str, table: str, key: str, known: Iterable[str]) -> ConfigError:
    """The error for ``table.key`` not among the ``known`` keys of ``[table]``."""
    known = list(known)
    return ConfigError(f"{where}: unknown key '{table}.{key}'{did_you_mean(key, known)};"
                       f" known keys in [{table}]: {', '.join(known)}")
