"""Camera groups on host threads, for the Warp CPU device.

A Warp CPU launch runs its whole grid on one core and releases the interpreter lock while
it runs (Warp >= 1.3 keeps the thread index off static storage, so one kernel may run in
several host threads at once). Kernels whose cameras are independent of each other (each
camera's threads read and write only that camera's slices, atomics included) can therefore
be launched once per group of cameras, on array views sliced along the camera axis, one
group per core: the same results, bit for bit, in a fraction of the time.

On CUDA there is one group (the device runs every camera's threads in one launch, and a
frame's launches are captured in a graph); the callers keep their single launch there.

``camera_groups(device, cameras, threads=None)`` gives the ranges; ``run_parallel(fns)``
runs callables side by side (the first on the calling thread) and re-raises the first error.
``launch(kernel, dim, inputs, outputs, device)`` is ``wp.launch``, on the CPU device replaying
a recorded launch when the same arrays and values come again (:class:`LaunchCache`).
"""

from __future__ import annotations

import os
import threading
import weakref
from concurrent.futures import ThreadPoolExecutor

import warp as wp

__all__ = ["cpu_threads", "camera_groups", "run_parallel", "ViewCache", "LaunchCache", "launch"]

_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def cpu_threads() -> int:
    """Host threads for the CPU device's camera groups: ``MOCAP_THREADS`` when set (e.g. 1
    for each of several tracking processes run side by side), else the cores this process
    may use (its affinity where the system tells it)."""
    env = os.environ.get("MOCAP_THREADS", "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"MOCAP_THREADS={env!r}: give a whole number of threads >= 1 (or unset it to use "
                             "every core this process may run on)")
        return n
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def camera_groups(device, cameras: int, threads: int | None = None) -> list[tuple[int, int]]:
    """Camera ranges ``[(c0, c1), ...]`` covering ``0..cameras``: one range on CUDA; on the
    CPU device one per thread (``threads``, default :func:`cpu_threads`), at most one per
    camera, of near-equal sizes."""
    cameras = int(cameras)
    if cameras < 1:
        return []
    n = 1
    if getattr(device, "is_cpu", False):
        n = max(1, min(int(threads) if threads is not None else cpu_threads(), cameras))
    bounds = [round(i * cameras / n) for i in range(n + 1)]
    return [(bounds[i], bounds[i + 1]) for i in range(n)]


def _pool(workers: int) -> ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:
        if _POOL is None or _POOL._max_workers < workers:
            old, _POOL = _POOL, ThreadPoolExecutor(max_workers=workers, thread_name_prefix="mocap-cameras")
            if old is not None:
                old.shutdown(wait=False)
        return _POOL


def run_parallel(fns) -> None:
    """Call every function of ``fns`` (no arguments), the first on this thread and the rest
    on the shared pool, and wait for all; the first exception is raised after all ended."""
    fns = list(fns)
    if len(fns) <= 1:
        for f in fns:
            f()
        return
    futures = [_pool(len(fns) - 1).submit(f) for f in fns[1:]]
    error = None
    try:
        fns[0]()
    except BaseException as e:  # noqa: BLE001  (re-raised below, after the others ended)
        error = e
    for fut in futures:
        try:
            fut.result()
        except BaseException as e:  # noqa: BLE001
            error = error or e
    if error is not None:
        raise error


class ViewCache:
    """``cache(a, start, stop, axis=0)``: ``a[start:stop]`` along ``axis`` (0, 1 or 2) of a Warp
    array, kept for the next call with the same array. Making a view costs ~40 us in
    Python, and the grouped ICP slices the same buffers every iteration. Each owner (a node
    buffer, a solver, a background model) keeps its own cache, freed with it; at most
    ``maxsize`` views, the oldest dropped first (an array made anew for each call only
    misses); an entry holds its array, so an id is not reused while the entry lives. The
    whole axis is the array itself, so one code path serves one group and several."""

    def __init__(self, maxsize: int = 64):
        self.maxsize = int(maxsize)
        self._views: dict = {}
        self._lock = threading.Lock()

    def __call__(self, a, start: int, stop: int, axis: int = 0):
        if start == 0 and stop == a.shape[axis]:
            return a  # the whole axis (one group, as on CUDA): the array itself, no view
        key = (id(a), int(start), int(stop), int(axis))
        with self._lock:
            hit = self._views.get(key)
        if hit is not None and hit[0] is a:
            return hit[1]
        v = a[start:stop] if axis == 0 else a[:, start:stop] if axis == 1 else a[:, :, start:stop]
        with self._lock:
            if len(self._views) >= self.maxsize:
                del self._views[next(iter(self._views))]
            self._views[key] = (a, v)
        return v


class LaunchCache:
    """``cache(kernel, dim, inputs, outputs, device)``: ``wp.launch``, replaying a recorded
    launch (``record_cmd=True``) when the kernel, the grid and every argument come again.

    On the CPU device a launch of a dozen arguments costs ~30 us of packing in Python, a
    replay ~6 us, and an ICP iteration makes ~30 launches (bench/NOTES.md section 40).
    A recorded launch holds raw pointers, so an entry is only ever replayed with the very
    arrays it was recorded with: arrays are matched by identity through weak references
    (an array freed since, whose id a new one may reuse, never matches, and the cache keeps
    no array alive); numbers, vectors and matrices by value. A struct is matched by its
    identity (weakly, as an array) and the values of its fields, its arrays by identity:
    the recorded launch holds the struct's own ctypes value, which its fields write in
    place, so a replay finds the fields as the key has them (and a struct freed since, or
    one of its arrays, never matches). A launch with any other argument is launched
    plainly, never recorded. At most ``maxsize`` entries, the oldest dropped first.

    The recorded command's entry points are taken from the module executable it keeps
    loaded: ``wp.launch`` records the hooks of the executable it loaded, the command then
    loads its own, and when two host threads made a module's first launches together these
    were two executables, the hooks' one released (a crash on the first replay, section 40).
    Recordings are made one at a time."""

    def __init__(self, maxsize: int = 512):
        self.maxsize = int(maxsize)
        self._entries: dict = {}
        self._lock = threading.Lock()
        self._record = threading.Lock()
        self.hits = 0
        self.misses = 0

    @staticmethod
    def _key(args, arrays=None):
        """(key, the arrays and structs to match by identity) of launch arguments ``args``,
        or (None, None) for an argument of another kind."""
        key = []
        arrays = [] if arrays is None else arrays
        for a in args:
            if isinstance(a, wp.array):
                key.append(("a", id(a)))
                arrays.append(a)
            elif isinstance(a, (bool, int, float)):
                key.append((type(a), a))
            elif wp.types.type_is_scalar(type(a)) and hasattr(a, "value"):  # wp.uint64(...) and the like
                key.append((type(a), a.value))
            elif wp.types.type_is_vector(type(a)):
                key.append((type(a), tuple(a)))
            elif wp.types.type_is_matrix(type(a)):
                key.append((type(a), tuple(tuple(r) for r in a)))
            elif _is_struct(a):
                fields, _ = LaunchCache._key([getattr(a, name) for name in a._cls.vars], arrays)
                if fields is None:
                    return None, None
                key.append(("s", id(a), fields))
                arrays.append(a)
            else:
                return None, None
        return tuple(key), arrays

    def __call__(self, kernel, dim, inputs, outputs=(), device=None):
        device = wp.get_device(device)
        key, arrays = self._key(list(inputs) + list(outputs)) if self.maxsize > 0 else (None, None)
        if key is None:
            wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device)
            return
        dim = tuple(dim) if isinstance(dim, (tuple, list)) else (int(dim),)
        key = (id(kernel), dim, device.alias, len(inputs), key)
        with self._lock:
            hit = self._entries.get(key)
        if hit is not None and hit[0] is kernel and all(r() is a for r, a in zip(hit[2], arrays)):
            self.hits += 1
            hit[1].launch()
            return
        self.misses += 1
        with self._record:
            cmd = wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device, record_cmd=True)
            kept = getattr(cmd, "module_exec", None)
            if kept is None or not hasattr(kept, "get_kernel_hooks"):
                # a Warp whose commands keep no executable of their own: launch plainly
                self.maxsize = 0
                wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device)
                return
            # the entry points of the module executable the command keeps loaded (see above)
            cmd.hooks = kept.get_kernel_hooks(kernel)
        cmd.fwd_args = cmd.adj_args = None  # (kept for a CPU capture only) the entry holds no array
        cmd.launch()
        with self._lock:
            if len(self._entries) >= self.maxsize:
                del self._entries[next(iter(self._entries))]
            self._entries[key] = (kernel, cmd, [weakref.ref(a) for a in arrays])


def _is_struct(a) -> bool:
    """Whether ``a`` is a Warp struct instance (``wp.types.is_struct`` where this Warp has it)."""
    test = getattr(wp.types, "is_struct", None)
    if test is not None:
        return bool(test(a))
    return hasattr(a, "_cls") and hasattr(a, "__ctype__") and hasattr(getattr(a, "_cls"), "vars")


_LAUNCHES = LaunchCache()


def launch(kernel, dim, inputs, outputs=(), device=None) -> None:
    """``wp.launch`` of ``kernel`` (``inputs``, ``outputs`` as lists): on the CPU device
    through the shared :class:`LaunchCache` (``MOCAP_LAUNCH_CACHE=0`` for plain launches),
    elsewhere plain (CUDA's frames replay as graphs)."""
    device = wp.get_device(device)
    if device.is_cpu and _CACHE_ON:
        _LAUNCHES(kernel, dim, inputs, outputs, device)
    else:
        wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device)


_CACHE_ON = os.environ.get("MOCAP_LAUNCH_CACHE", "1").strip() not in ("0", "off", "false", "no")
