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
_PR_SET_CHILD_SUBREAPER = 36  # Linux: orphaned descendants are re-parented to this process, not to init
_PR_GET_CHILD_SUBREAPER = 37


class TaskFailed(Exception):
    """The task raised in its worker; `traceback` is the worker's traceback text."""

    def __init__(self, kind: str, message: str, trace: str):
        super().__init__(f"{kind}: {message}")
        self.kind, self.message, self.traceback = kind, message, trace


class WorkerLost(Exception):
    """The worker died during the task, or was killed because the task ran past its limit; `phase` is the
    label of the task's last `limit` call (None before any). `outside`: killed by SIGKILL from outside (the
    kernel's OOM killer, an operator), twice: no verdict on the agent."""

    def __init__(self, message: str, phase: str | None = None, outside: bool = False):
        super().__init__(message)
        self.phase = phase
        self.outside = outside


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


def _subreaper(on: bool) -> bool | None:
    """Make this process the reaper of its orphaned descendants, or stop (Linux): a process the agent starts in a
    session of its own, then abandons, is re-parented here, where `reap_children` finds it. Returns whether it
    was one before, None where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        before = ctypes.c_int(0)
        if libc.prctl(_PR_GET_CHILD_SUBREAPER, ctypes.byref(before), 0, 0, 0) != 0:
            return None
        return bool(before.value) if libc.prctl(_PR_SET_CHILD_SUBREAPER, int(on), 0, 0, 0) == 0 else None
    except (OSError, AttributeError):
        return None


def children(pid: int | None = None) -> set[int]:
    """The child processes of `pid` (this process by default), from /proc (empty where there is none)."""
    pid = os.getpid() if pid is None else pid
    found: set[int] = set()
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as stream:
                found.update(int(child) for child in stream.read().split())
    except OSError:
        pass
    return found


def reap_children(keep: set[int] = frozenset(), rounds: int = 20) -> int:
    """SIGKILL every child of this process but `keep`, and what is re-parented to it as they die (it is a
    subreaper), until none is left; returns how many were killed."""
    killed = 0
    for _ in range(rounds):
        targets = children() - set(keep)
        if not targets:
            break
        for pid in targets:
            try:
                os.kill(pid, signal.SIGKILL)
                killed += 1
            except OSError:
                pass
        deadline = time.monotonic() + 1.0
        waiting = set(targets)
        while waiting and time.monotonic() < deadline:
            for pid in list(waiting):
                try:
                    if os.waitpid(pid, os.WNOHANG)[0] == 0:
                        continue
                except OSError:  # gone, or not ours to wait for
                    pass
                waiting.discard(pid)
            time.sleep(0.005)  # their own children are re-parented here as they die
    return killed


_CLONE_NEWNS, _CLONE_NEWUSER = 0x00020000, 0x10000000
_MS_RDONLY, _MS_REMOUNT, _MS_BIND, _MS_REC, _MS_PRIVATE = 1, 32, 4096, 16384, 1 << 18


def read_only(paths: Sequence[str]) -> bool:
    """Make `paths` read-only for this process and its children (Linux: a private mount namespace in which each
    is bind-mounted read-only over itself; as root directly, otherwise inside a user namespace that maps this
    user to itself). Files already open stay writable. False, changing nothing, where the kernel refuses."""
    if not paths:
        return True
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        uid, gid = os.getuid(), os.getgid()
        if libc.unshare(_CLONE_NEWNS) != 0:
            if libc.unshare(_CLONE_NEWUSER | _CLONE_NEWNS) != 0:
                return False
            for name, text in (("setgroups", "deny"), ("uid_map", f"{uid} {uid} 1"), ("gid_map", f"{gid} {gid} 1")):
                with open(f"/proc/self/{name}", "w") as stream:
                    stream.write(text)
        if libc.mount(b"none", b"/", None, _MS_REC | _MS_PRIVATE, None) != 0:  # nothing leaks to the host
            return False
        for path in paths:
            target = os.fsencode(os.path.realpath(path))
            if (libc.mount(target, target, None, _MS_BIND | _MS_REC, None) != 0
                    or libc.mount(None, target, None, _MS_BIND | _MS_REMOUNT | _MS_RDONLY, None) != 0):
                return False
        return True
    except (OSError, AttributeError):
        return False


def _serve(connection, parent: int, function, initializer, initargs, output: str | None,
           protect: Sequence[str] = ()) -> None:
    global _CHANNEL
    os.setpgid(0, 0)
    for number in (signal.SIGINT, signal.SIGTERM, signal.SIGALRM):
        signal.signal(number, signal.SIG_DFL)  # not the parent's handlers, inherited through fork
    _die_with_parent(parent)
    _subreaper(True)
    if output is not None:  # the agent's prints, and its children's, never hold the caller's stdout open
        sys.stdout.flush()
        sys.stderr.flush()
        sink = os.open(output, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.dup2(sink, 1)
        os.dup2(sink, 2)
        os.close(sink)
        stdin = os.open(os.devnull, os.O_RDONLY)
        os.dup2(stdin, 0)
        os.close(stdin)
    read_only(protect)  # after the output is open: the agent cannot write there, what it prints still goes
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
        reap_children()  # what the task started ends with it, escaped into a session of its own or not
        connection.send(result)


class _Worker:
    def __init__(self, context, function, initializer, initargs, start_limit: float, output: str | None = None,
                 protect: Sequence[str] = ()):
        parent_end, child_end = context.Pipe()
        self.process = context.Process(target=_serve, daemon=True,
                                       args=(child_end, os.getpid(), function, initializer, initargs, output, protect))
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
              output: str | None = None, protect: Sequence[str] = ()) -> Iterator[tuple[tuple, object]]:
    """Run `function(*task)` for every task on `workers` supervised processes; yields (task, result) as tasks
    finish, where a failed task's result is a `TaskFailed` or `WorkerLost`. Raises `WorkerStartFailed` if
    a worker's initializer fails. A worker killed by SIGKILL that this function did not send (the OOM killer, an
    operator) gets its task again on a fresh worker, once; a second such death is a `WorkerLost` with `outside`.
    Stopping the iteration (or an exception in the caller, e.g. Ctrl-C) kills every worker at once; finished
    results have been yielded by then. The workers' stdout and stderr go to `output` (appended) when given, not
    to this process's; the folders `protect` are read-only in the workers where Linux allows it (`read_only`);
    whatever a worker started and left behind is killed at the end of each task, and what escaped a killed worker
    is killed when the iteration ends (Linux)."""
    context = multiprocessing.get_context("fork")  # the parent's imports are shared: a worker starts in ms
    pending = deque(enumerate(tasks))
    pool: list[_Worker] = []
    retried: set[int] = set()
    ours_before = children()  # the caller's own children are never touched
    was_reaper = _subreaper(True)

    def start() -> _Worker:
        return _Worker(context, function, initializer, initargs, start_limit, output, protect)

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
                outside = False
                if not worker.process.is_alive():
                    worker.process.join()
                    lost = f"worker process died ({_exit_reason(worker.process.exitcode)})"
                    outside = worker.process.exitcode == -signal.SIGKILL  # this loop kills only past deadlines
                elif time.monotonic() > worker.deadline:
                    lost = f"took longer than {worker.limit:g} s: its worker process was killed"
                if lost is not None:
                    worker.kill()
                    if not worker.ready:
                        raise WorkerStartFailed(f"while starting: {lost}")
                    if worker.task is not None and outside and worker.task not in retried:
                        retried.add(worker.task)  # not the agent's doing, probably: once more, on a fresh worker
                        pending.appendleft((worker.task, tasks[worker.task]))
                    elif worker.task is not None:
                        if outside:
                            lost += " twice, from outside (out of memory or an operator's kill?), not the agent's doing"
                        yield tasks[worker.task], WorkerLost(lost, worker.phase, outside)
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
        if was_reaper is not None:  # what a killed worker left running was re-parented here
            reap_children(keep=ours_before)
            if not was_reaper:
                _subreaper(False)
