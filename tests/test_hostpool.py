"""Camera groups on host threads (mocap.hostpool)."""

import gc
import threading

import numpy as np

import pytest
import warp as wp

from mocap.hostpool import LaunchCache, ViewCache, camera_groups, cpu_threads, run_parallel
from mocap.kernels import raster


def test_groups_cover_the_cameras_in_near_equal_ranges(monkeypatch):
    cpu = wp.get_device("cpu")
    assert camera_groups(cpu, 4, threads=2) == [(0, 2), (2, 4)]
    assert camera_groups(cpu, 3, threads=2) == [(0, 2), (2, 3)]
    assert camera_groups(cpu, 2, threads=8) == [(0, 1), (1, 2)]  # at most one per camera
    assert camera_groups(cpu, 5, threads=1) == [(0, 5)]
    assert camera_groups(cpu, 0) == []
    monkeypatch.setenv("MOCAP_THREADS", "3")
    assert cpu_threads() == 3
    assert camera_groups(cpu, 6) == [(0, 2), (2, 4), (4, 6)]


@pytest.mark.parametrize("value", ["0", "two", "-1"])
def test_bad_thread_count_says_what_to_give(monkeypatch, value):
    monkeypatch.setenv("MOCAP_THREADS", value)
    with pytest.raises(ValueError, match="MOCAP_THREADS"):
        cpu_threads()


def test_run_parallel_runs_all_and_raises_after_all_ended():
    seen, lock = [], threading.Lock()

    def ok(k):
        with lock:
            seen.append(k)

    def bad():
        raise RuntimeError("group failed")

    run_parallel([lambda k=k: ok(k) for k in range(4)])
    assert sorted(seen) == [0, 1, 2, 3]
    seen.clear()
    with pytest.raises(RuntimeError, match="group failed"):
        run_parallel([lambda: ok(0), bad, lambda: ok(2)])
    assert sorted(seen) == [0, 2]


def test_view_cache_keeps_each_view_of_the_same_array():
    a = wp.array(np.arange(24, dtype=np.float32).reshape(2, 3, 4), device="cpu")
    b = wp.zeros_like(a)
    cache = ViewCache(maxsize=2)
    v = cache(a, 1, 3, axis=1)
    assert cache(a, 1, 3, axis=1) is v  # made once
    np.testing.assert_array_equal(v.numpy(), a.numpy()[:, 1:3])
    np.testing.assert_array_equal(cache(a, 1, 2).numpy(), a.numpy()[1:2])
    assert cache(b, 1, 3, axis=1) is not v  # another array, its own view; the oldest dropped
    assert cache(a, 1, 3, axis=1) is not v


def _filled(a, value):
    return bool(np.all(a.numpy() == np.uint64(value)))


def test_launch_cache_replays_only_for_the_same_arrays_and_values():
    """A replay runs the kernel again (the array's new contents are overwritten); another
    value, another array or a freed array's successor is recorded anew; the oldest entry
    goes past ``maxsize``; a struct argument is never recorded."""
    cache = LaunchCache(maxsize=2)
    keys = wp.zeros(8, dtype=wp.uint64, device="cpu")
    cache(raster.clear_keys, 8, [keys, 5], device="cpu")
    assert (cache.misses, cache.hits) == (1, 0) and _filled(keys, 5)
    keys.zero_()
    cache(raster.clear_keys, 8, [keys, 5], device="cpu")
    assert (cache.misses, cache.hits) == (1, 1) and _filled(keys, 5)
    cache(raster.clear_keys, 8, [keys, 7], device="cpu")  # another value
    assert (cache.misses, cache.hits) == (2, 1) and _filled(keys, 7)
    cache(raster.clear_keys, 8, [keys, wp.uint64(7)], device="cpu")  # a Warp scalar, by value
    assert cache.misses == 3 and _filled(keys, 7)
    other = wp.zeros(8, dtype=wp.uint64, device="cpu")
    cache(raster.clear_keys, 8, [other, 7], device="cpu")  # another array: the first entry goes
    assert cache.misses == 4 and _filled(other, 7)
    keys.zero_()
    cache(raster.clear_keys, 8, [keys, 5], device="cpu")
    assert cache.misses == 5 and _filled(keys, 5)
    # an array freed since its launch was recorded: its successor (whatever its id) is new
    for _ in range(20):
        del other
        gc.collect()
        other = wp.zeros(8, dtype=wp.uint64, device="cpu")
        m = cache.misses
        cache(raster.clear_keys, 8, [other, 7], device="cpu")
        assert cache.misses == m + 1 and _filled(other, 7)
    from mocap.kernels import levelset as K

    assert LaunchCache._key([keys, 3, K.LocalStats()]) == (None, None)  # launched plainly


def test_launch_cache_first_launches_from_two_threads_then_replays():
    """Two host threads recording their first launches at once (as the camera groups do)
    and replaying them: each entry runs the entry points of the executable it keeps."""
    cache = LaunchCache()
    bufs = [wp.zeros(1 << 14, dtype=wp.uint64, device="cpu") for _ in range(2)]
    barrier = threading.Barrier(2)

    def group(g):
        barrier.wait()
        for it in range(50):
            cache(raster.clear_keys, bufs[g].shape[0], [bufs[g], 100 * g + 1], device="cpu")

    run_parallel([lambda g=g: group(g) for g in range(2)])
    assert cache.misses == 2 and cache.hits == 98
    assert _filled(bufs[0], 1) and _filled(bufs[1], 101)
    for _, cmd, _ in cache._entries.values():
        assert cmd.hooks is cmd.module_exec.get_kernel_hooks(raster.clear_keys)
