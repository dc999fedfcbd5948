"""Supervised worker processes: every task runs in a child process that the parent can kill.

Why not `concurrent.futures.ProcessPoolExecutor`: it cannot stop a running task (an agent stuck in native
code hangs the run forever), a worker that dies breaks the whole pool without saying which task killed it,
and its workers outlive a parent killed by SIGTERM or SIGKILL. Here the parent owns each worker:

- a task has a wall-clock limit, enforced from outside: past it the worker's process group is killed and
  replaced. A task can set a new limit for the rest of its work with `limit(seconds)` (the runner gives the
  scene cache and the agent separate limits);
- a dead worker costs exactly its own task, reported as `WorkerLost`;
- a worker is in its own process group (a terminal's Ctrl-C reaches the parent only, which then kills the
  workers) and dies with its parent (PR_SET_PDEATHSIG on Linux, a watchdog thread elsewhere);
- the initializer (e.g. the agent's constructor) runs once per worker; if it fails, the run stops before
  any task with `WorkerStartFailed`.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import wait as wait_for_any

_CHANNEL = None  # in a worker: its connection to the parent
_PR_SET_PDEATHSIG = 1


class TaskFailed(Exception):
    """The task raised in its worker; `traceback` is the worker's traceback text."""

    def __init__(self, kind: str, message: str, trace: str):
        super().__init__(f"{kind}: {message}")
        self.kind, self.message, self.traceback = kind, message, trace


class WorkerLost(Exception):
    """The worker died during the task, or was killed because the task ran past its limit; `phase` is the
    label of the task's last `limit` call (None before any)."""

    def __init__(self, message: str, phase: str | None = None):
        super().__init__(message)
        self.phase = phase


class WorkerStartFailed(RuntimeError):
    """The initializer raised (or hung, or crashed the worker) before any task could run."""


def in_worker() -> bool:
    return _CHANNEL is not None


def limit(seconds: float, phase: str) -> None:
    """From inside a task: the rest of it, called `phase`, must finish within `seconds` (wall clock), or its
    worker is killed. Outside a supervised worker (a direct call, Ray) this does nothing."""
    if _CHANNEL is not None:
        _CHANNEL.send(("limit", float(seconds), phase))


def _describe(error: BaseException) -> tuple[str, str, str]:
    return type(error).__name__, str(error), "".join(traceback.format_exception(error))


def _die_with_parent(parent: int) -> None:
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):  # not Linux: poll instead (a hang that holds the GIL escapes this)
        def watch():
            while os.getppid() == parent:
                time.sleep(0.5)
            os._exit(1)
        threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent:  # the parent died before the death signal was armed
        os._exit(1)


def _serve(connection, parent: int, function, initializer, initargs) -> None:
    global _CHANNEL
    os.setpgid(0, 0)
    for number in (signal.SIGINT, signal.SIGTERM, signal.SIGALRM):
        signal.signal(number, signal.SIG_DFL)  # not the parent's handlers, inherited through fork
    _die_with_parent(parent)
    _CHANNEL = connection
    try:
        if initializer is not None:
            initializer(*initargs)
    except BaseException as error:  # noqa: BLE001 - whatever the initializer does, the parent reports it
        connection.send(("start_failed", _describe(error)))
        return
    connection.send(("ready",))
    while True:
        try:
            task = connection.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        try:
            result = ("done", function(*task))
        except BaseException as error:  # noqa: BLE001 - SystemExit and KeyboardInterrupt included: the task's failure
            result = ("failed", _describe(error))
        sys.stdout.flush()
        connection.send(result)


class _Worker:
    def __init__(self, context, function, initializer, initargs, start_limit: float):
        parent_end, child_end = context.Pipe()
        self.process = context.Process(target=_serve, args=(child_end, os.getpid(), function, initializer, initargs),
                                       daemon=True)
        self.process.start()
        child_end.close()
        try:
            os.setpgid(self.process.pid, self.process.pid)  # also here: no window in which killpg misses it
        except OSError:
            pass
        self.connection = parent_end
        self.ready = False
        self.task: int | None = None
        self.phase: str | None = None
        self.limit = start_limit
        self.deadline = time.monotonic() + start_limit

    def give(self, index: int, task: tuple, seconds: float) -> bool:
        try:
            self.connection.send(task)
        except (BrokenPipeError, OSError):
            return False
        self.task, self.phase, self.limit, self.deadline = index, None, seconds, time.monotonic() + seconds
        return True

    def kill(self) -> None:
        for kill in (lambda: os.killpg(self.process.pid, signal.SIGKILL), self.process.kill):
            try:
                kill()
            except (ProcessLookupError, PermissionError, OSError, AttributeError):
                pass
        self.process.join(5)
        self.connection.close()


def _exit_reason(code: int | None) -> str:
    if code is None:
        return "exit status unknown"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


def run_tasks(function: Callable, tasks: Sequence[tuple], workers: int, task_limit: float,
              initializer: Callable | None = None, initargs: tuple = (), start_limit: float = 300.0,
              ) -> Iterator[tuple[tuple, object]]:
    """Run `function(*task)` for every task on `workers` supervised processes; yields (task, result) as tasks
    finish, where a failed task's result is a `TaskFailed` or `WorkerLost`. Raises `WorkerStartFailed` if
    a worker's initializer fails. Stopping the iteration (or an exception in the caller, e.g. Ctrl-C) kills
    every worker at once; finished results have been yielded by then."""
    context = multiprocessing.get_context("fork")  # the parent's imports are shared: a worker starts in ms
    pending = deque(enumerate(tasks))
    pool: list[_Worker] = []

    def start() -> _Worker:
        return _Worker(context, function, initializer, initargs, start_limit)

    try:
        pool = [start() for _ in range(max(1, min(workers, len(tasks))))] if tasks else []
        while pool and (pending or any(w.task is not None for w in pool)):
            deadline = min(w.deadline for w in pool)
            wait_for_any([w.connection for w in pool] + [w.process.sentinel for w in pool],
                         None if deadline == float("inf") else max(0.0, deadline - time.monotonic()))
            for position, worker in enumerate(pool):
                lost = None
                try:
                    while worker.connection.poll():
                        kind, *body = worker.connection.recv()
                        if kind == "ready":
                            worker.ready = True
                            worker.deadline = float("inf")
                        elif kind == "start_failed":
                            name, message, _ = body[0]
                            raise WorkerStartFailed(f"{name}: {message}")
                        elif kind == "limit":
                            worker.limit, worker.phase = body
                            worker.deadline = time.monotonic() + worker.limit
                        else:
                            index, worker.task, worker.deadline = worker.task, None, float("inf")
                            yield tasks[index], body[0] if kind == "done" else TaskFailed(*body[0])
                except (EOFError, OSError):
                    pass  # the worker is gone; its exit is handled below
                if not worker.process.is_alive():
                    worker.process.join()
                    lost = f"worker process died ({_exit_reason(worker.process.exitcode)})"
                elif time.monotonic() > worker.deadline:
                    lost = f"took longer than {worker.limit:g} s: its worker process was killed"
                if lost is not None:
                    worker.kill()
                    if not worker.ready:
                        raise WorkerStartFailed(f"while starting: {lost}")
                    if worker.task is not None:
                        yield tasks[worker.task], WorkerLost(lost, worker.phase)
                    if not pending:
                        pool[position] = None
                        continue
                    pool[position] = worker = start()
                if worker.ready and worker.task is None and pending:
                    index, task = pending.popleft()
                    if not worker.give(index, task, task_limit):
                        pending.appendleft((index, task))
            pool = [worker for worker in pool if worker is not None]
    finally:
        for worker in pool:
            if worker is not None:
                worker.kill()
