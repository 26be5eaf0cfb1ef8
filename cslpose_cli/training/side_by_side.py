"""Jobs of a run trained side by side: a few spawned processes that take the next job index until
none is left, and send their events to the parent.

On a 2-core CPU, two processes of one thread each trained 1.35 times the crops per second of one
process with two threads (docs/train.md, "Networks side by side on one machine"), so a run of one
network per object trains several networks at once. The parent keeps the run folder's shared files
(run.json) and the progress display; each child writes only its own networks' folders.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import queue
from typing import Callable

#: Seconds the parent waits for an event before it checks that its children are still alive.
POLL_S = 1.0


def run_side_by_side(count: int, at_once: int, worker: Callable, args: tuple,
                     on_event: Callable[[str, object], None]) -> dict[int, object]:
    """Run ``worker(*args, take, emit)`` in ``at_once`` spawned processes and wait for them.

    ``take()`` gives a child the next job index of ``range(count)`` (None when none is left);
    ``emit(kind, payload)`` sends an event to the parent: ("done", (index, result)) events are
    collected and returned as {index: result}, any other goes to ``on_event(kind, payload)`` in the
    parent. An exception in a child is raised in the parent (the children still running are
    stopped); so is a child that dies (RuntimeError with its exit code). ``worker`` and ``args``
    must be picklable (a module-level function, plain data).
    """
    ctx = mp.get_context("spawn")  # fork would copy the parent's OpenMP and loader threads' state
    counter, events = ctx.Value("i", 0), ctx.Queue()
    procs = [ctx.Process(target=_child, args=(worker, args, count, counter, events), daemon=True)
             for _ in range(at_once)]
    for p in procs:
        p.start()
    done: dict[int, object] = {}
    exited = 0
    try:
        while exited < len(procs):
            try:
                kind, payload = events.get(timeout=POLL_S)
            except queue.Empty:
                dead = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
                if dead:
                    raise RuntimeError(f"a training process died (exit code {dead[0]})") from None
                continue
            if kind == "exit":
                exited += 1
            elif kind == "error":
                raise payload
            elif kind == "done":
                done[payload[0]] = payload[1]
            else:
                on_event(kind, payload)
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join()
    return done


def _child(worker: Callable, args: tuple, count: int, counter, events) -> None:
    parent = os.getppid()

    def take() -> int | None:
        with counter.get_lock():
            index = counter.value
            counter.value += 1
        return index if index < count else None

    def emit(kind: str, payload) -> None:
        if os.getppid() != parent:  # the parent was killed: stop too (checkpoints are written atomically)
            os._exit(1)
        events.put((kind, payload))

    try:
        worker(*args, take, emit)
        events.put(("exit", None))
    except BaseException as err:  # KeyboardInterrupt too: the parent learns why the child stops
        try:
            pickle.dumps(err)
        except Exception:
            err = RuntimeError(f"{type(err).__name__}: {err}")
        events.put(("error", err))
