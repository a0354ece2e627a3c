"""The farm worker: a spawned process that builds its scenes once and simulates the chunks it is sent.

Protocol over one duplex pipe (tuples, pickled by ``multiprocessing``; arrays travel as numpy buffers, the
MuJoCo model never does: each worker builds its own):

====================  =====================================================================
parent → worker       ``(RUN, batch, chunk, Batch)``, ``(PING, token)``, ``(STOP,)``
worker → parent       ``(READY, pid)`` once at start; ``(STARTED, batch, chunk)`` on receipt of a chunk;
                      ``(RESULT, batch, chunk, {field: array})`` or
                      ``(ERROR, batch, chunk, is_value_error, type name, message, traceback)``;
                      ``(PONG, token, scenes, rollouts)``
====================  =====================================================================

A worker exits on ``STOP`` or when the parent's end of the pipe closes (the parent died), ignores SIGINT
(the parent decides when the farm stops; a Ctrl-C in a terminal reaches the whole process group), and
seeds anything worker-local with its own seed.
"""

from __future__ import annotations

import os
import signal
from multiprocessing.connection import Connection

from avatar_station.farm.base import Batch, SimulatorCache, seed_worker, simulate

RUN, PING, STOP = "run", "ping", "stop"
READY, STARTED, RESULT, ERROR, PONG = "ready", "started", "result", "error", "pong"


def serve(conn: Connection, seed: int, kind: str, nthread: int, target_only: bool) -> None:
    """The worker's main loop (the target of the spawned process)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    seed_worker(seed)
    cache = SimulatorCache(kind, nthread, target_only)
    rollouts = 0
    try:
        conn.send((READY, os.getpid()))
        while True:
            try:
                message = conn.recv()
            except EOFError:
                return
            op = message[0]
            if op == STOP:
                return
            if op == PING:
                conn.send((PONG, message[1], cache.scenes, rollouts))
            elif op == RUN:
                _, batch_id, chunk_id, batch = message
                conn.send((STARTED, batch_id, chunk_id))
                conn.send(_run(cache, batch_id, chunk_id, batch))
                rollouts += batch.size
    except (BrokenPipeError, ConnectionResetError):
        return  # the parent went away
    finally:
        cache.close()


def _run(cache: SimulatorCache, batch_id: int, chunk_id: int, batch: Batch) -> tuple[object, ...]:
    arrays, error = simulate(cache, batch)
    if error is not None:
        return (ERROR, batch_id, chunk_id, *error)
    return (RESULT, batch_id, chunk_id, arrays)
