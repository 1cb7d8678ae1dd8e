"""Single entry point of the benchmarks: ``python bench/run.py [--only NAME ...] [--devices cpu,cuda:0]``.

Run it as a script from anywhere (``python bench/run.py``); it discovers every
``bench/bench_*.py`` next to it, calls its ``run(devices)``, prints one table and writes
``bench/results/all.json`` (device names, library versions, every row). Speed is measured
here only, never asserted in tests.

Interface of a benchmark module ``bench/bench_<name>.py``
--------------------------------------------------------
``run(devices: list[str]) -> list[dict]``
    ``devices`` are Warp device names to time on (``"cpu"``, and ``"cuda:0"`` when present);
    peers that do not run on Warp (NumPy references, OpenCV, ...) are timed once, in the
    same call, with ``device="host"``. Return one dict per measurement with the keys

    ``case``       str, what is measured, e.g. ``"point pose"``
    ``impl``       str, which implementation, e.g. ``"warp"``, ``"numpy"``, ``"cv2.solvePnP"``
    ``device``     str, the Warp device name, or ``"host"`` for non-Warp peers
    ``size``       dict of the problem sizes, e.g. ``{"correspondences": 100, "cameras": 4}``
    ``median_ms``  float, median wall time of one call after warm-up, milliseconds
    ``min_ms``     float, fastest call, milliseconds
    ``repeats``    int, number of timed calls

    and optionally ``reference_ms`` (a number from the paper or a target, with ``note``
    saying where it comes from) and any other JSON-serialisable keys (accuracy numbers, ...).
    ``bench`` (the module's ``<name>``) is filled in by this runner.

Use :func:`time_call` for the timing: it warms up, synchronises the Warp device after every
call (``wp.synchronize_device``) so GPU work is inside the measured time, and returns the
``median_ms`` / ``min_ms`` / ``repeats`` keys. Prebuild inputs and device arrays outside
the timed function. To make a module runnable on its own (it then writes
``bench/results/<name>.json``), end it with::

    if __name__ == "__main__":
        from run import standalone
        standalone("<name>", run)

(``run`` is importable because Python puts a script's folder, ``bench/``, on the path.)
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import math
import platform
import statistics
import sys
import time
import traceback
from pathlib import Path
from typing import Callable, Iterable

__all__ = ["time_call", "device_time", "default_devices", "environment", "print_table", "standalone", "main"]

BENCH_DIR = Path(__file__).resolve().parent
RESULTS_DIR = BENCH_DIR / "results"


def default_devices() -> list[str]:
    """``["cpu"]`` plus ``"cuda:0"`` when Warp sees a GPU."""
    import warp as wp

    _quiet(wp)
    wp.init()
    return ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


def _quiet(wp) -> None:
    """Silence Warp's start-up banner and module-load lines (they would interleave the table)."""
    if hasattr(wp, "LOG_WARNING"):  # warp >= 1.10
        wp.config.log_level = wp.LOG_WARNING
    else:
        wp.config.quiet = True


def time_call(
    fn: Callable[[], object],
    *,
    device: str | None = None,
    warmup: int = 3,
    repeats: int = 30,
    max_seconds: float = 10.0,
) -> dict:
    """Time ``fn()``: ``warmup`` untimed calls, then up to ``repeats`` timed calls (fewer if
    they exceed ``max_seconds`` in total, at least 3). With a Warp ``device`` the device is
    synchronised after every call. Returns ``{"median_ms", "min_ms", "repeats"}``."""
    sync = _synchroniser(device)
    for _ in range(warmup):
        fn()
        sync()
    times = []
    start = time.perf_counter()
    while len(times) < repeats:
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
        if time.perf_counter() - start > max_seconds and len(times) >= 3:
            break
    return {
        "median_ms": 1e3 * statistics.median(times),
        "min_ms": 1e3 * min(times),
        "repeats": len(times),
    }


def device_time(fn: Callable[[], object], device: str, *, warmup: int = 3, repeats: int = 30) -> dict | None:
    """The device's own time of ``fn()``'s kernels and copies on a CUDA ``device``, from
    Warp's CUDA activity timer (``wp.timing_begin``): ``warmup`` untimed calls, then
    ``repeats`` calls timed together, each call's activities summed. Returns
    ``{"device_median_ms", "device_min_ms", "device_repeats"}``, or None on the CPU (or when
    the calls recorded no activity). Unlike :func:`time_call`'s wall time it leaves out the
    host's launch and synchronisation (~20-30 us a call), which at the level set's sizes is
    as long as the kernel itself (bench/NOTES.md section 5)."""
    import warp as wp

    if not wp.get_device(device).is_cuda:
        return None
    for _ in range(warmup):
        fn()
    wp.synchronize_device(device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_MEMCPY | getattr(wp, "TIMING_MEMSET", 0))
    for _ in range(repeats):
        fn()
    wp.synchronize_device(device)
    records = wp.timing_end()
    if not records or len(records) % repeats:
        return None
    k = len(records) // repeats  # each call's activities, in launch order
    per_call = [sum(r.elapsed for r in records[i * k:(i + 1) * k]) for i in range(repeats)]
    return {"device_median_ms": statistics.median(per_call), "device_min_ms": min(per_call),
            "device_repeats": repeats}


def _synchroniser(device: str | None) -> Callable[[], None]:
    if device is None or device == "host":
        return lambda: None
    import warp as wp

    return lambda: wp.synchronize_device(device)


def environment(devices: Iterable[str]) -> dict:
    """Device names and library versions recorded with every result file."""
    versions = {"python": platform.python_version()}
    for mod in ("numpy", "warp", "cv2", "scipy"):
        try:
            versions[mod] = importlib.import_module(mod).__version__
        except Exception:  # a missing optional library is recorded, not fatal
            versions[mod] = None
    names = {}
    try:
        import warp as wp

        _quiet(wp)
        for d in devices:
            names[d] = wp.get_device(d).name
    except Exception as exc:  # noqa: BLE001 - recorded so the file says why names are missing
        names["error"] = repr(exc)
    return {
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "devices": names,
        "versions": versions,
    }


def _fmt_size(size) -> str:
    if isinstance(size, dict):
        return " ".join(f"{k}={v}" for k, v in size.items())
    return "" if size is None else str(size)


def _fmt_ms(x) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.4g}"


_TABLE_KEYS = {"bench", "case", "impl", "device", "size", "median_ms", "min_ms", "repeats", "reference_ms", "note"}


def print_table(rows: list[dict], file=sys.stdout) -> None:
    """One aligned table: bench, case, impl, device, size, median ms, min ms, repeats, ref ms,
    and any further keys of a row (accuracy numbers, ...) in a last column."""
    head = ["bench", "case", "impl", "device", "size", "median ms", "min ms", "n", "ref ms", "other"]
    body = [
        [
            str(r.get("bench", "")),
            str(r.get("case", "")),
            str(r.get("impl", "")),
            str(r.get("device", "")),
            _fmt_size(r.get("size")),
            _fmt_ms(r.get("median_ms")),
            _fmt_ms(r.get("min_ms")),
            str(r.get("repeats", "")),
            _fmt_ms(r.get("reference_ms")),
            " ".join(f"{k}={_fmt_ms(v) if isinstance(v, float) else v}" for k, v in r.items() if k not in _TABLE_KEYS),
        ]
        for r in rows
    ]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(head)]
    line = "  ".join(h.ljust(w) for h, w in zip(head, widths))
    print(line, file=file)
    print("-" * len(line), file=file)
    for b in body:
        print("  ".join(c.ljust(w) for c, w in zip(b, widths)), file=file)


def _write_json(path: Path, devices: list[str], rows: list[dict], errors: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {**environment(devices), "rows": rows, "errors": errors}
    path.write_text(json.dumps(payload, indent=2, default=_json_default) + "\n")


def _json_default(obj):
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:
        pass
    return str(obj)


def _run_module(name: str, run_fn, devices: list[str]) -> tuple[list[dict], str | None]:
    try:
        rows = list(run_fn(devices))
    except Exception:  # one failing benchmark must not hide the others' numbers
        return [], traceback.format_exc()
    for r in rows:
        r.setdefault("bench", name)
    return rows, None


def standalone(name: str, run_fn, argv: list[str] | None = None) -> list[dict]:
    """Run one benchmark module on its own: print its table, write ``results/<name>.json``."""
    args = _parser().parse_args(argv)
    devices = _devices(args.devices)
    rows, err = _run_module(name, run_fn, devices)
    print_table(rows)
    if err:
        print(err, file=sys.stderr)
    _write_json(RESULTS_DIR / f"{name}.json", devices, rows, {name: err} if err else {})
    return rows


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="*", default=None, help="benchmark names (bench_<name>.py) to run")
    p.add_argument("--devices", default=None, help="comma-separated Warp devices (default: cpu[,cuda:0])")
    return p


def _devices(spec: str | None) -> list[str]:
    return [d.strip() for d in spec.split(",") if d.strip()] if spec else default_devices()


def discover() -> dict[str, Path]:
    """``{name: path}`` of every ``bench_<name>.py`` beside this file, sorted by name."""
    return {p.stem[len("bench_"):]: p for p in sorted(BENCH_DIR.glob("bench_*.py"))}


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    devices = _devices(args.devices)
    found = discover()
    if args.only:
        unknown = sorted(set(args.only) - set(found))
        if unknown:
            print(f"unknown benchmark(s) {unknown}; available: {sorted(found)}", file=sys.stderr)
            return 2
        found = {k: v for k, v in found.items() if k in args.only}
    rows: list[dict] = []
    errors: dict[str, str] = {}
    for name, path in found.items():
        print(f"[bench] {name} on {devices} ...", file=sys.stderr, flush=True)
        try:
            module = _load(name, path)
            run_fn = module.run
        except Exception:
            errors[name] = traceback.format_exc()
            continue
        got, err = _run_module(name, run_fn, devices)
        rows.extend(got)
        if err:
            errors[name] = err
    print_table(rows)
    for name, err in errors.items():
        print(f"\n[bench] {name} FAILED:\n{err}", file=sys.stderr)
    _write_json(RESULTS_DIR / "all.json", devices, rows, errors)
    print(f"\nwrote {RESULTS_DIR / 'all.json'}", file=sys.stderr)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
