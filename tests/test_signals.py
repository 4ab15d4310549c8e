"""Signals that stop a run: handled through a relay thread, never by taking a lock in the handler."""

import signal
import subprocess
import sys
import textwrap
import time

from pipeline.core import relay_signals

CHILD = textwrap.dedent("""
    import signal, sys, threading
    from pipeline.core._signals import relay_signals
    flag = threading.Event()
    signal.signal(signal.SIGUSR1, signal.SIG_IGN)   # restored after: the parent keeps sending
    with relay_signals({signal.SIGUSR1: flag.set}):
        print("ready", flush=True)
        n = 0
        while n < 1500:                      # the main thread lives inside Event.wait
            if flag.wait(0.00005):
                flag.clear()
                n += 1
    print("done", n, flush=True)
""")


def test_a_signal_storm_during_event_waits_neither_hangs_nor_recurses():
    """With ``flag.set`` as the handler itself this child dies of RecursionError or hangs:
    the handler runs in the main thread while it holds the event's lock (seen as a hung
    Ctrl-C of the acquisition engine)."""
    proc = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    deadline = time.monotonic() + 20
    while proc.poll() is None and time.monotonic() < deadline:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(0.001)
    out, err = proc.communicate(timeout=5)
    assert proc.returncode == 0, err[-2000:]
    assert out.strip() == "done 1500"


def test_outside_the_main_thread_nothing_is_installed():
    import threading


    before = signal.getsignal(signal.SIGUSR1)
    seen = []

    def worker():
        with relay_signals({signal.SIGUSR1: lambda: None}):
            seen.append(signal.getsignal(signal.SIGUSR1))

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == [before] and signal.getsignal(signal.SIGUSR1) is before
