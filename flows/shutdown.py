"""Servers this project starts end with the process that started them, however it is asked to end.

Prefect's temporary API server (a uvicorn subprocess that the CLI, the demo, the fault campaigns and the test
harness start) is stopped by an atexit hook, and a Dask LocalCluster by its context manager. Python's default
SIGTERM and SIGHUP actions end the interpreter without running either, which left an orphaned server using CPU
90 minutes after a `make test` stopped by SIGTERM. Turned into an exception, the signal unwinds the process
instead: context managers exit, atexit hooks run, children stop. SIGINT already raises KeyboardInterrupt.
SIGKILL cannot be caught; the server then stays up, as any child of a killed process does.

Unwinding is not enough while tasks are in flight: Prefect runs them in worker threads, and the interpreter joins
every such thread before its atexit hooks run, so a flywheel told to stop kept collecting until its rollout tasks
finished (minutes), server and all. So a signal also starts a grace period; if the process is still there when it
ends, its child processes are told to stop (rollout workers commit whole episodes only, so nothing committed is
lost, and a rerun resumes), the atexit hooks run (the server stops) and the process exits.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import signal
import threading
import time
from pathlib import Path

SIGNALS = (signal.SIGTERM, signal.SIGHUP)
GRACE_S = 15.0  # for in-flight work to unwind by itself before it is stopped


def _children() -> list[int]:
    """This process's direct children (Linux /proc; none found elsewhere): multiprocessing workers and the
    subprocesses it started alike (a lerobot-train run, the Prefect server)."""
    me, found = os.getpid(), []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if fields and int(fields[1]) == me:
            found.append(int(stat.parent.name))
    return found


_finishing = threading.Event()  # set by the first signal: one grace period, however many handlers see it


def _finish_after(grace_s: float, code: int) -> None:
    if _finishing.is_set():
        return
    _finishing.set()

    def finish() -> None:
        time.sleep(grace_s)
        for pid in _children():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)
        atexit._run_exitfuncs()
        os._exit(code)

    threading.Thread(target=finish, name="veritas-shutdown", daemon=True).start()


def end_with_signals(exception: type[BaseException] = SystemExit) -> None:
    """Make SIGTERM and SIGHUP raise `exception` in the main thread (SystemExit(128 + signal) for a command;
    KeyboardInterrupt under pytest, which reports a SystemExit inside a test as a failure and carries on). A second
    signal ends the process at once, as if no handler were set. Handlers set by someone else are left alone."""
    if threading.current_thread() is not threading.main_thread():
        return  # only the main thread may set handlers; a command's main thread does

    def unwind(signum, frame):
        signal.signal(signum, signal.SIG_DFL)
        _finish_after(GRACE_S, 128 + signum)
        if exception is SystemExit:
            raise SystemExit(128 + signum)
        raise exception()

    for number in SIGNALS:
        if signal.getsignal(number) in (signal.SIG_DFL, None):
            signal.signal(number, unwind)
    _grace_under_prefect_flows_too()


def _grace_under_prefect_flows_too() -> None:
    """While a flow runs, Prefect swaps its own SIGTERM handler in (a bridge that raises TerminationSignal in the
    main thread) and puts the previous one back only once the flow has unwound, which waits for the flow's
    in-flight tasks: a flywheel sent SIGTERM mid-collection went on collecting for minutes (2026-12-25), its
    grace period never started. So Prefect's bridge starts the grace period too, then does what it did. The
    bridge is looked up by name when a flow starts (prefect.utilities.engine.capture_sigterm), so wrapping the
    module's function is enough; a Prefect without it is left as it is (tests/test_flows.py would say so)."""
    from prefect.utilities import engine

    bridge = getattr(engine, "_prefect_sigterm_handler", None)
    if bridge is None or getattr(bridge, "starts_grace", False):
        return

    def bridge_with_grace(sig_num, *args):
        _finish_after(GRACE_S, 128 + sig_num)
        return bridge(sig_num, *args)

    bridge_with_grace.starts_grace = True
    engine._prefect_sigterm_handler = bridge_with_grace
