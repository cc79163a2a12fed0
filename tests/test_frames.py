"""evade.frames.frame_of_columns: one block per column, no memory shared with what it was given
but the columns it is told to take."""

from __future__ import annotations

import numpy as np
import pandas as pd

from evade.frames import frame_of_columns, frame_of_pieces


def test_columns_are_copies_in_blocks_of_their_own_but_the_taken_ones():
    out = np.arange(12.0).reshape(4, 3)          # a filter's (n, k) output
    t = np.arange(4.0)
    made = np.ones(4)
    cat = pd.Categorical.from_codes([0, 1, 1, 0], categories=["a", "b"])
    df = frame_of_columns({"t": t, "x": out[:, 0], "y": out[:, 2], "made": made, "mode": cat}, take=("made",))
    assert list(df.columns) == ["t", "x", "y", "made", "mode"]
    assert df._mgr.nblocks == 5
    np.testing.assert_array_equal(df["y"].to_numpy(), [2.0, 5.0, 8.0, 11.0])
    assert df["mode"].dtype == "category" and list(df["mode"]) == ["a", "b", "b", "a"]
    out[:, :] = -1.0
    t[:] = -1.0
    assert (df["x"].to_numpy() >= 0).all() and (df["t"].to_numpy() >= 0).all()
    assert np.shares_memory(df["made"].to_numpy(), made)
    df.loc[df.index[0], "t"] = 99.0               # and a write into the frame leaves the inputs alone
    assert t[0] == -1.0


def test_pieces_joined_column_by_column_equal_pandas_concat():
    rng = np.random.default_rng(0)

    def piece(n):
        return pd.DataFrame({"t": rng.normal(size=n), "active": rng.random(n) > 0.5,
                             "reason": pd.array(rng.choice(["", "low speed"], n), dtype="str"),
                             "mode": pd.Categorical.from_codes(rng.integers(0, 2, n), categories=["a", "b"])})

    pieces = [piece(n) for n in (5, 0, 7, 3)]
    expected = pd.concat(pieces, ignore_index=True)
    sizes: list[int] = []
    joined = frame_of_pieces(pieces, joined=sizes.append)
    assert sizes == [15 * 8, 15 * 1, joined["reason"].array.nbytes, joined["mode"].array.nbytes]
    pd.testing.assert_frame_equal(joined, expected, check_exact=True)
    assert all(p.shape[1] == 0 for p in pieces)          # the pieces' columns went as they were joined
    one = piece(4)
    assert frame_of_pieces([one]) is one
