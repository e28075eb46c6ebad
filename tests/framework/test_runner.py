"""framework/runner.py around a node: what it does once the node's outputs are written."""

from __future__ import annotations

import logging
import threading

import irmap.framework.runner as runner


class StuckBus:
    """Stands in for a bus whose close never returns (a callback thread of the bus library that does not end)."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.closing = threading.Event()

    def close(self) -> None:
        self.closing.set()
        self.release.wait(30)


def test_a_bus_that_does_not_close_keeps_neither_the_process_nor_the_session(monkeypatch, caplog, capfd):
    """_close_bus gives the close BUS_CLOSE_S, then returns, saying so with every thread's stack (main() then
    exits the process with os._exit, which no thread left behind can hold up); a bus that closes in time
    returns at once, saying nothing."""
    monkeypatch.setattr(runner, "BUS_CLOSE_S", 0.2)
    bus = StuckBus()
    with caplog.at_level(logging.WARNING):
        runner._close_bus(bus, logging.getLogger("test"))
    assert bus.closing.is_set() and "the bus did not close within 0.2 s" in caplog.text
    assert "test_runner.py\", line" in capfd.readouterr().err  # the stuck close among the stacks
    bus.release.set()
    caplog.clear()
    quick = StuckBus()
    quick.release.set()
    runner._close_bus(quick, logging.getLogger("test"))
    assert quick.closing.is_set() and not caplog.text
