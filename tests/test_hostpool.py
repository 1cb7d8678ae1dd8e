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

    assert LaunchCache._key([keys, 3, K.LocalStats()]) == (None, None)  # a struct with unset arrays: plainly


def test_launch_cache_replays_a_struct_with_its_fields_as_they_are():
    """A struct argument is matched by identity and field values: a changed field is a new
    entry, the old values again replay the first entry (whose recorded struct is the same
    one, so it reads the fields as they are now), another struct with equal fields is new."""
    from mocap.kernels import correspond as kk

    dev = "cpu"
    NI, NR, H, W = 2, 3, 16, 16
    img_n = wp.array(np.tile([0.0, 0.0, 1.0], (1, 1, NI, 1)).astype(np.float32), dtype=wp.vec3, device=dev)
    img_m = wp.array(np.array([[[[0.1, 0.0, 0.0], [0.0, 0.2, 0.0]]]], np.float32), dtype=wp.vec3, device=dev)
    img_count = wp.array([[NI]], dtype=wp.int32, device=dev)
    rim_point = wp.array(np.random.default_rng(0).normal(size=(1, 1, NR, 3)).astype(np.float32), dtype=wp.vec3,
                         device=dev)
    rim_count = wp.array([[NR]], dtype=wp.int32, device=dev)

    def rule_struct(inside_px):
        r = kk.RimRule()
        r.uv = wp.array(np.full((1, 1, NR, 2), 8.0, np.float32), dtype=wp.vec2, device=dev)
        r.mask = mask
        r.unmodelled = unmodelled
        r.inside_px = inside_px
        r.M_R = wp.array(np.eye(3, dtype=np.float32)[None], dtype=wp.mat33, device=dev)
        r.M_t = wp.zeros(1, dtype=wp.vec3, device=dev)
        r.cut = wp.vec3(0.0, 0.0, 1.0)  # no rim point is far from the cut
        return r

    mask = wp.array(np.ones((1, 1, H, W), np.uint8), dtype=wp.uint8, device=dev)  # rim inside the silhouette
    unmodelled = wp.array([[1]], dtype=wp.int32, device=dev)
    keys = wp.zeros((1, 1, NI + NR), dtype=wp.uint64, device=dev)
    cache = LaunchCache()

    def pulled(rule):
        keys.fill_(kk.NO_KEY)
        cache(kk.match_partial, (1, 1, NI + NR, 1), [img_n, img_m, img_count, rim_point, rim_count, 1, rule, 8],
              [keys], device=dev)
        return keys.numpy()[0, 0, NI:] != np.uint64(kk.NO_KEY)

    rule = rule_struct(3)
    assert not pulled(rule).any() and (cache.misses, cache.hits) == (1, 0)  # the rule holds every pull
    rule.inside_px = 0  # the rule off: every rim point pulls
    assert pulled(rule).all() and (cache.misses, cache.hits) == (2, 0)
    rule.inside_px = 3
    assert not pulled(rule).any() and (cache.misses, cache.hits) == (2, 1)
    rule.inside_px = 0
    assert pulled(rule).all() and (cache.misses, cache.hits) == (2, 2)
    assert not pulled(rule_struct(3)).any() and cache.misses == 3  # another struct, equal fields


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
