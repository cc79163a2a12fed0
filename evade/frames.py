"""DataFrames of whole-drive columns, built without pandas' consolidating copy."""

from __future__ import annotations

from typing import Any, Collection, Mapping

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
