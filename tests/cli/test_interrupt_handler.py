"""The evade process's SIGINT handler (evade.cli.main.interrupt_outside_numba_callbacks): a
KeyboardInterrupt anywhere but inside numba's run-time unpickling callback, where numba's wrapper
does not check for an exception (a segmentation fault, or an error a tuning took for a failed
evaluation); there the signal comes again a few milliseconds later."""

from __future__ import annotations

import signal
import sys
import time

import pytest

from evade.cli import main as cli_main


def _frame_in(filename: str):
    """A real frame whose code comes from ``filename`` (and its caller, this test)."""
    ns: dict = {"sys": sys}
    exec(compile("def f():\n    return sys._getframe()\n", filename, "exec"), ns)
    return ns["f"]()


def test_the_handler_raises_keyboardinterrupt_in_ordinary_code():
    assert not cli_main._in_numba_runtime_callback(sys._getframe())
    with pytest.raises(KeyboardInterrupt):
        cli_main.interrupt_outside_numba_callbacks(signal.SIGINT, sys._getframe())


def test_inside_numba_unpickling_the_signal_is_deferred_and_comes_again(monkeypatch):
    frame = _frame_in("/venv/lib/python3.11/site-packages/numba/core/serialize.py")
    assert cli_main._in_numba_runtime_callback(frame)
    assert not cli_main._in_numba_runtime_callback(_frame_in("/venv/site-packages/numba/core/dispatcher.py"))
    raised = []
    monkeypatch.setattr(cli_main.signal, "raise_signal", raised.append)
    cli_main.interrupt_outside_numba_callbacks(signal.SIGINT, frame)      # no exception here
    t_end = time.monotonic() + 5.0
    while not raised and time.monotonic() < t_end:
        time.sleep(0.001)
    assert raised == [signal.SIGINT]


def test_only_the_process_entry_point_installs_it():
    before = signal.getsignal(signal.SIGINT)
    cli_main.main(["--version"])
    assert signal.getsignal(signal.SIGINT) is before
