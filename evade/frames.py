"""DataFrames of whole-drive columns, built without pandas' consolidating copy."""

from __future__ import annotations

from typing import Any, Callable, Collection, Mapping

import numpy as np
import pandas as pd


def frame_of_columns(columns: Mapping[str, Any], take: Collection[str] = ()) -> pd.DataFrame:
    """A DataFrame of ``columns`` (name -> 1-D array or pandas array, in order), each column in a
    block of its own and a copy of the given one, except the columns named in ``take``: arrays the
    caller made for this table alone, which the frame takes as they are (the caller must not write
    into them afterwards).

    ``pd.DataFrame(dict)`` copies all columns of a dtype into one 2-D block; for the 58 float
    columns of a one-hour nav table that takes 0.3 s and, while it runs, twice their memory. One
    copy per column takes less than half of that, nothing for the columns taken, and the frame
    shares no memory with arrays the caller keeps (a time axis, a filter's (n, k) output).
    """
    return pd.DataFrame({k: v if k in take else (np.array(v) if isinstance(v, np.ndarray) else v.copy())
                         for k, v in columns.items()}, copy=False)


def frame_of_pieces(pieces: list[pd.DataFrame], joined: Callable[[int], None] | None = None) -> pd.DataFrame:
    """The consecutive row pieces of one table (same columns, same dtypes) as one frame, joined
    column by column: each column of the pieces is let go once it is joined (``pd.concat`` would
    hold every piece and the whole table at once); ``joined(nbytes)`` after each joined column
    (e.g. a heap trim). The pieces are emptied; a single piece is returned as it is."""
    if len(pieces) == 1:
        return pieces[0]
    cols: dict[str, Any] = {}
    for c in list(pieces[0].columns):
        parts = [p[c] for p in pieces]
        if all(isinstance(p.dtype, np.dtype) for p in parts):
            cols[c] = np.concatenate([p.to_numpy() for p in parts])
        else:                                # a pandas dtype (strings, categories): pandas joins it
            cols[c] = pd.concat(parts, ignore_index=True).array
        del parts
        for p in pieces:
            del p[c]
        if joined is not None:
            joined(cols[c].nbytes)
    return pd.DataFrame(cols, copy=False)
