"""Ctrl-C during a long run: stop at the next safe point instead of in the middle of a step.

A ``KeyboardInterrupt`` raised inside a kernel launch leaves the simulator between the launches of one
step (the device's step counter ahead of the host's, forces half summed): a checkpoint saved then does
not resume to the uninterrupted run. :class:`DeferredInterrupt` turns the first SIGINT into a request
that the run loop polls where its state is whole; a second SIGINT interrupts at once, as usual.
SIGTERM (``kill``, ``timeout``, a batch scheduler's end of job: Slurm sends it some 30 s before SIGKILL) is
taken the same way, so such a run also stops at a whole state and saves; it killed the process at once.
"""

import signal
import threading


class DeferredInterrupt:
    """Context manager: the first Ctrl-C (SIGINT) or SIGTERM sets :attr:`requested`; a second raises
    KeyboardInterrupt.

    Calling the object returns :attr:`requested` (pass it as a run's ``stop_requested``). Outside the main
    thread it installs nothing; on the main thread it takes SIGINT where Python's default handler has it and
    SIGTERM where the default action (termination) has it, and leaves a signal with any other handler (or
    ignored) as it is.

    Args:
        log: Optional ``log(message)`` told of the first Ctrl-C.
    """

    def __init__(self, log=None):
        self.log = log
        self.requested = False
        #: The signal that asked (``signal.SIGINT`` or ``signal.SIGTERM``), or None: a command's exit status is
        #: 128 + it by convention (130, 143).
        self.signal = None
        self._previous = {}

    def __call__(self) -> bool:
        return self.requested

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.signal = signum
        if self.log is not None:
            if signum == signal.SIGINT:
                self.log("interrupt: stopping at the end of this interval (Ctrl-C again to abort at once, without "
                         "saving)")
            else:
                self.log(f"{signal.Signals(signum).name} received: stopping at the end of this interval (a second "
                         "one, or Ctrl-C, aborts at once, without saving)")

    def __enter__(self):
        self.requested, self.signal = False, None  # a reused instance: the last run's Ctrl-C does not stop this one
        if threading.current_thread() is threading.main_thread():
            for signum, default in ((signal.SIGINT, signal.default_int_handler), (signal.SIGTERM, signal.SIG_DFL)):
                if signal.getsignal(signum) is default:
                    self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc):
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)
        self._previous = {}
        return False
