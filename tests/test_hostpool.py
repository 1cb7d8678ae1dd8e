"""Camera groups on host threads (mocap.hostpool)."""

import threading

import numpy as np

import pytest
import warp as wp

from mocap.hostpool import ViewCache, camera_groups, cpu_threads, run_parallel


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
