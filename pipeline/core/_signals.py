"""Signals that stop a run, without taking a lock inside the signal handler.

A Python signal handler runs in the main thread between two bytecodes, possibly while that
thread holds a lock. ``stop_event.set()`` in a handler takes the event's lock: if the main
thread was just re-taking it at the end of ``stop_event.wait(timeout)``, the handler waits for
itself forever (seen: ``hivbdm acquire`` hung after Ctrl-C, stuck in ``Event.set`` inside
``Event.wait``). Here the handler only writes a byte to a pipe (async-signal-safe, no lock);
a relay thread reads it and runs the action.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

_QUIT = b"\0"


@contextmanager
def relay_signals(actions: dict[int, Callable[[], None]], *, once: bool = False) -> Iterator[None]:
    """While inside, each signal in ``actions`` runs its action in a relay thread. With
    ``once`` the handler before ours is back after the first delivery (a second Ctrl-C then
    raises KeyboardInterrupt). Outside the main thread (where signals cannot be handled) this
    does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    read_fd, write_fd = os.pipe()
    code = {sig: bytes([n]) for n, sig in enumerate(actions, start=1)}
    by_code = {code[sig]: action for sig, action in actions.items()}
    previous = {sig: signal.getsignal(sig) for sig in actions}

    def restore(sig: int) -> None:
        signal.signal(sig, previous[sig] if previous[sig] is not None else signal.SIG_DFL)

    def handler(sig: int, _frame) -> None:
        os.write(write_fd, code[sig])
        if once:
            restore(sig)

    def relay() -> None:
        while (byte := os.read(read_fd, 1)) and byte != _QUIT:
            by_code[byte]()

    thread = threading.Thread(target=relay, name="signal-relay", daemon=True)
    thread.start()
    for sig in actions:
        signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig in actions:
            restore(sig)
        os.write(write_fd, _QUIT)
        thread.join(timeout=5)
        os.close(read_fd)
        os.close(write_fd)

