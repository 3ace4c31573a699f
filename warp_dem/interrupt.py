"""Ctrl-C during a long run: stop at the next safe point instead of in the middle of a step.

A ``KeyboardInterrupt`` raised inside a kernel launch leaves the simulator between the launches of one
step (the device's step counter ahead of the host's, forces half summed): a checkpoint saved then does
not resume to the uninterrupted run. :class:`DeferredInterrupt` turns the first SIGINT into a request
that the run loop polls where its state is whole; a second SIGINT interrupts at once, as usual.
"""

import signal
import threading


class DeferredInterrupt:
    """Context manager: the first Ctrl-C (SIGINT) sets :attr:`requested`; a second raises KeyboardInterrupt.

    Calling the object returns :attr:`requested` (pass it as a run's ``stop_requested``). Outside the main
    thread, or where SIGINT already has a handler other than Python's default, it installs nothing and
    Ctrl-C behaves as usual.

    Args:
        log: Optional ``log(message)`` told of the first Ctrl-C.
    """

    def __init__(self, log=None):
        self.log = log
        self.requested = False
        self._previous = None

    def __call__(self) -> bool:
        return self.requested

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        if self.log is not None:
            self.log("interrupt: stopping at the end of this interval (Ctrl-C again to abort at once, without "
                     "saving)")

    def __enter__(self):
        self.requested = False  # a reused instance: the last run's Ctrl-C does not stop this one
        if threading.current_thread() is threading.main_thread() and \
                signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
        return False
