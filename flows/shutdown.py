"""Servers this project starts end with the process that started them, however it is asked to end.

Prefect's temporary API server (a uvicorn subprocess that the CLI, the demo, the fault campaigns and the test
harness start) is stopped by an atexit hook, and a Dask LocalCluster by its context manager. Python's default
SIGTERM and SIGHUP actions end the interpreter without running either, which left an orphaned server using CPU
90 minutes after a `make test` stopped by SIGTERM. Turned into an exception, the signal unwinds the process
instead: context managers exit, atexit hooks run, children stop. SIGINT already raises KeyboardInterrupt.
SIGKILL cannot be caught; the server then stays up, as any child of a killed process does.
"""

from __future__ import annotations

import signal
import threading

SIGNALS = (signal.SIGTERM, signal.SIGHUP)


def end_with_signals(exception: type[BaseException] = SystemExit) -> None:
    """Make SIGTERM and SIGHUP raise `exception` in the main thread (SystemExit(128 + signal) for a command;
    KeyboardInterrupt under pytest, which reports a SystemExit inside a test as a failure and carries on). A second
    signal ends the process at once, as if no handler were set. Handlers set by someone else are left alone."""
    if threading.current_thread() is not threading.main_thread():
        return  # only the main thread may set handlers; a command's main thread does

    def unwind(signum, frame):
        signal.signal(signum, signal.SIG_DFL)
        if exception is SystemExit:
            raise SystemExit(128 + signum)
        raise exception()

    for number in SIGNALS:
        if signal.getsignal(number) in (signal.SIG_DFL, None):
            signal.signal(number, unwind)
