"""The gnss_reference decoder: a second UBX receiver on /gnss/ubx_reference, its own table on the
logger clock through the main receiver's time pulse."""

from __future__ import annotations

import numpy as np

from evade.formats.decoders import REGISTRY
from evade.formats.drive import open_drive
from evade.formats.mcap import ChannelInfo


def _channel(topic, enc):
    return ChannelInfo(id=1, topic=topic, message_encoding=enc, schema_name="", schema_encoding="", count=0)


def test_the_reference_topic_goes_to_its_own_decoder():
    assert REGISTRY.lookup(_channel("/gnss/ubx_reference", "ubx")) == "gnss_reference"
    assert REGISTRY.lookup(_channel("/gnss/ubx", "ubx")) == "ubx"
    assert REGISTRY.lookup(_channel("/gnss/other_ubx", "ubx")) == "ubx"


def test_reference_receiver_table_on_the_logger_clock(rtk_drive, sample_drive):
    d = open_drive(rtk_drive)
    assert "reference" not in d.tables                   # NCOM removed
    g, main = d.tables["gnss_reference"], d.tables["gnss"]
    assert list(g.columns) == list(main.columns)
    pd_main = sample_drive.tables["gnss"]
    assert len(main) == len(pd_main)                      # the main receiver is untouched
    truth = sample_drive.truth
    # the epochs were encoded at truth rows: t_valid through the time pulse lands on those rows' t
    dt = np.interp(g["itow"], truth["t_gps"], truth["t"]) - g["t_valid"]
    assert np.max(np.abs(dt)) < 1e-4
    assert np.all(np.abs(g["t_avail"] - g["t_valid"] - 0.05) < 1e-3)
    assert g["valid"].all() and len(g) > 200
    assert d.info["gnss_reference"]["time"] == "time pulse of /gnss/ubx"
