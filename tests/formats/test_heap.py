"""formats.heap: a trim only where it gives back enough to be worth its millisecond."""

from __future__ import annotations

from evade.formats import heap


def test_a_trim_only_for_enough_freed_memory(monkeypatch):
    calls = []
    monkeypatch.setattr(heap, "_MALLOC_TRIM", lambda pad: calls.append(pad))
    heap.return_free_memory(heap.TRIM_WORTH_BYTES - 1)   # a one-hour drive's column: not worth it
    assert calls == []
    heap.return_free_memory(heap.TRIM_WORTH_BYTES)
    heap.return_free_memory()                            # after a phase: always
    assert calls == [0, 0]


def test_without_glibc_nothing_is_done(monkeypatch):
    monkeypatch.setattr(heap, "_MALLOC_TRIM", False)
    heap.return_free_memory()
    heap.return_free_memory(10 * heap.TRIM_WORTH_BYTES)
