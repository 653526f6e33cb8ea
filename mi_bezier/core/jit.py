"""Where and how the package runs its Dr.Jit work: one rule for frozen kernels and builds.

Two facts of Dr.Jit 1.5 shape every kernel launch of the package:

- Recordings belong to a thread (one frozen function must not record or replay on two
  threads at once), and nothing may be evaluated inside symbolic code (loops, conditionals,
  calls being traced). A frozen function (:func:`drjit.freeze`) is therefore recorded and
  replayed only where :func:`may_evaluate` holds: on the main thread, outside symbolic
  code. Elsewhere its body is traced like any other code. Mitsuba's parallel scene
  loader constructs shapes on the threads of Dr.Jit's pool, where launching kernels crashed,
  and an integrator may need a build while its loop is being recorded: such builds run on a
  thread of their own (:func:`run_apart`).
- While a frozen function records, Dr.Jit refuses to enqueue host functions, and releasing
  an array that views foreign memory (a numpy array mapped without a copy, an Embree scene)
  enqueues one: the process aborts. Python's cyclic garbage collector may run at any
  allocation and release such arrays held by unreachable objects, so it is paused while a
  frozen function records or replays (:func:`collector_paused`).

:func:`frozen` puts both rules around :func:`drjit.freeze`; every frozen kernel of the
package is made by it.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import threading

import drjit as dr

#: Recordings a frozen function keeps by default (the least recently used is dropped): Dr.Jit
#: records again for inputs of another layout (types, which arrays share a width, the
#: alignment of mapped numpy memory), of which the package's kernels see a few.
RECORDINGS = 8


def may_evaluate() -> bool:
    """Whether the calling thread may launch kernels, and record or replay a frozen function,
    now: the main thread, outside symbolic code."""
    return threading.current_thread() is threading.main_thread() and \
        not dr.flag(dr.JitFlag.SymbolicScope)


@contextlib.contextmanager
def collector_paused():
    """Keep Python's cyclic garbage collector from running automatically inside the block.

    The collector's state is process-wide: other threads' allocations do not trigger it
    either until the block ends, when its previous state is restored (so nested blocks
    compose). Garbage made meanwhile is collected at a later allocation, outside.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def frozen(function=None, *, limit: int = RECORDINGS, warn_after: int | None = None):
    """``function`` as a frozen kernel (:func:`drjit.freeze`): recorded at its first call and
    replayed after, where :func:`may_evaluate` holds, with the collector paused
    (:func:`collector_paused`). Elsewhere ``function`` is traced as usual and its results
    evaluated (unless the caller is in symbolic code, where nothing may be evaluated).

    A decorator, bare (``@frozen``) or with arguments (``@frozen(limit=4)``).

    Args:
        function: the kernel; its Dr.Jit inputs and outputs are pytrees (Dr.Jit decides from
            them when to record again).
        limit: recordings kept (the least recently used is dropped).
        warn_after: recordings after which Dr.Jit warns (default ``2 * limit``).

    Returns:
        The wrapped function (its recordings are the attribute ``frozen``).
    """
    if function is None:
        return functools.partial(frozen, limit=limit, warn_after=warn_after)
    replay = dr.freeze(function, limit=limit,
                       warn_after=2 * limit if warn_after is None else warn_after)

    @functools.wraps(function)
    def call(*args):
        if may_evaluate():
            with collector_paused():
                return replay(*args)
        result = function(*args)
        if not dr.flag(dr.JitFlag.SymbolicScope):
            dr.eval(result)
        return result
    call.frozen = replay
    return call


def run_apart(build):
    """Run ``build()`` where it may launch kernels and return its result: at once where
    :func:`may_evaluate` holds, else on a thread of its own (waited for), so that a build
    requested by a shape in a loader's thread pool, or inside a symbolic loop of the
    caller's thread, launches its kernels like any other client. (Serialising such builds
    with a lock instead deadlocks the loader's pool, whose threads wait for one another.)

    Exceptions of ``build()`` are raised again in the caller's thread, without a reference
    cycle through the waiting frame: the objects the build's frames hold (a shape that failed
    to load, say) are freed as soon as the exception is.
    """
    if may_evaluate():
        return build()
    outcome = []

    def run():
        try:
            outcome.append((build(), None))
        except BaseException as e:  # raised again in the caller's thread
            outcome.append((None, e))

    worker = threading.Thread(target=run, name="mi_bezier-build")
    worker.start()
    worker.join()
    value, error = outcome.pop()
    if error is None:
        return value
    try:
        raise error
    finally:
        # The traceback holds this frame: without this, frame -> error -> traceback -> frame.
        del error


__all__ = ["RECORDINGS", "collector_paused", "frozen", "may_evaluate", "run_apart"]
