"""One function run in a forked child process beside the caller: a plan's second core.

An slpr plan's geometric starts (grid path, straight line; `planners.slpr`) do not depend on its
rollouts, and polishing them is about a quarter of a plan's time. Threads do not share that work:
the polish and the rollouts are Python between small numpy calls and hold the GIL (the default
engine's 13 tasks, rollouts beside the geometric polishes: 10.3 s in turn, 9.2 s in two threads).
A forked child sees the caller's memory as it was at the fork (copy-on-write, about 8 ms for the
planner's 200 MB), so the environment is neither sent nor kept in sync: the child judges on the
very state the plan does. It sends back its result pickled.

Where fork is not available, or the child fails, dies or does not answer within timeout_s (a
lock another thread held at the fork would hang it), ``result()`` is None, the failure logged,
and the caller computes the value itself. A call that is not waited for is killed when it is
closed (``with`` block). The child must not touch what only the parent's other threads own (ROS
handles): the function should be plain computation on data, its modules imported before the fork.
"""
from __future__ import annotations

import logging
import multiprocessing
from typing import Any, Callable

_LOG = logging.getLogger(__name__)


class ForkedCall:
    """function(*args) started in a forked child at construction; result() waits for it."""

    def __init__(self, function: Callable[..., Any], *args: Any, timeout_s: float = 30.0) -> None:
        self._process = None
        self.timeout_s = timeout_s
        if "fork" not in multiprocessing.get_all_start_methods():
            return
        context = multiprocessing.get_context("fork")
        self._receive, send = context.Pipe(duplex=False)
        self._process = context.Process(target=_run, args=(send, function, args), daemon=True)
        self._process.start()
        send.close()  # the child holds the only send end: its death ends recv() with EOFError

    def result(self) -> Any | None:
        """The child's return value; None without a child, or when it raised or died."""
        if self._process is None:
            return None
        try:
            if self._receive.poll(self.timeout_s):
                ok, value = self._receive.recv()
            else:
                ok, value = False, f"no answer within {self.timeout_s:g} s"
        except (EOFError, OSError) as error:
            self._process.join(timeout=5.0)  # its end can reach the pipe before its exit code is known
            ok, value = False, f"the child ended without a result ({error!r}, exit code {self._process.exitcode})"
        finally:
            self.close()
        if not ok:
            _LOG.warning("forked call failed: %s; computing it in this process", value)
            return None
        return value

    def close(self) -> None:
        """Kill the child if it still runs (its result was not needed) and reap it."""
        if self._process is None:
            return
        if self._process.is_alive():
            self._process.kill()
        self._process.join()
        self._receive.close()
        self._process = None

    def __enter__(self) -> ForkedCall:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def _run(send, function: Callable[..., Any], args: tuple) -> None:
    try:
        message = (True, function(*args))
    except Exception as error:  # noqa: BLE001 - any failure is reported; the caller computes it
        message = (False, repr(error))
    send.send(message)
    send.close()
