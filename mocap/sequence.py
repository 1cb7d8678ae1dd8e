"""Multi-camera sequence folders (DESIGN section 5).

::

    SEQ/
      calibration.toml          # or one *.toml, or EasyMocap intri.yml + extri.yml
      images/<cam>/000000.png   # or videos/<cam>.mp4 (any container OpenCV reads)
      masks/<cam>/000000.png    # optional silhouettes, 0 / 255
      background/<cam>/0.png    # optional: images of the empty scene (a per-pixel background model)
      ground_truth/joints.csv   # optional: frame,joint,x,y,z (metres, world)
      ground_truth/angles.csv   # optional: frame,<angle columns> (degrees)
      meta.json                 # optional: fps, frame count, notes

Decisions:

* Images come back **RGB**, uint8, batched over cameras: ``(C, H, W, 3)`` in the
  calibration's camera order (natural name order). Masks come back ``(C, H, W)`` uint8 with
  values 0 / 255 (anything above 127 is foreground).
* A camera's images are ``images/<cam>/`` (png, jpg, bmp, tif; frame ``i`` is the ``i``-th
  file in natural order) or, when that folder is absent, ``videos/<cam>.<ext>``. Folder and
  file names match calibration names exactly, else after lower-casing and dropping
  everything but letters and digits (``cam01.mp4`` serves calibration camera ``cam_01``).
* All cameras share one image size. An image up to 16 pixels (or 2 %) smaller or larger
  than its calibrated size is padded with black / cropped at the right and bottom to the
  calibrated size (pixel coordinates unchanged: encoders pad or cut there, e.g. the Pose2Sim
  demo videos are 1080 wide where the calibration says 1088), with a warning; a larger
  mismatch raises.
* Frame ``k`` of a :class:`Sequence` is the ``k``-th *selected* frame; ``frame_numbers[k]``
  is its number in the folder (the ``frame`` column of the ground-truth files).
* ``fps`` comes from ``meta.json``, else from the first video, else 30 (``fps_source`` says
  which).
"""

from __future__ import annotations

import json
import re
import threading
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .calibration import CalibrationError, load_calibration, natural_key
from .camera import Camera

__all__ = ["Sequence", "SequenceError", "open_sequence"]

_IMAGE_EXT = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
_VIDEO_EXT = {".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg"}
# size differences treated as encoder padding rather than a different resolution
_SIZE_SLACK_PX = 16
_SIZE_SLACK_FRAC = 0.02
_DEFAULT_FPS = 30.0


class SequenceError(ValueError):
    """A sequence folder is incomplete or inconsistent; the message says what to fix."""


def _norm(name: str) -> str:
    return re.sub(r"[^0-9a-z]", "", name.lower())


# --- frame sources ------------------------------------------------------------------------
class _ImageFiles:
    """One camera's frames as image files."""

    def __init__(self, cam: str, folder: Path, kind: str):
        self.cam, self.folder, self.kind = cam, folder, kind
        self.files = sorted((p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_EXT),
                            key=lambda p: natural_key(p.name))
        self.count = len(self.files)
        self.fps = None

    def read(self, i: int, *, gray: bool = False) -> np.ndarray:
        path = self.files[i]
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
        if img is None:
            raise SequenceError(f"camera {self.cam!r}: {self.kind} file {path} cannot be read (corrupt or truncated); re-export it")
        return img if gray else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def close(self):
        pass


class _VideoFile:
    """One camera's frames from a video; sequential reads avoid seeking. Reads are
    serialised (the tracker reads ahead on a thread; a batch may hold one sequence twice)."""

    def __init__(self, cam: str, path: Path, kind: str):
        self.cam, self.path, self.kind = cam, path, kind
        self._lock = threading.Lock()
        self.cap = cv2.VideoCapture(str(path))
        if not self.cap.isOpened():
            raise SequenceError(f"camera {self.cam!r}: video {path} cannot be opened (corrupt, or a codec OpenCV lacks); convert it to mp4 (H.264) or to images/")
        self.count = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(self.cap.get(cv2.CAP_PROP_FPS))
        self.fps = fps if np.isfinite(fps) and fps > 0 else None
        self.next = 0
        if self.count <= 0:
            raise SequenceError(f"camera {self.cam!r}: video {path} reports no frames; re-encode it")

    def read(self, i: int, *, gray: bool = False) -> np.ndarray:
        with self._lock:
            if i != self.next:
                self.cap.set(cv2.CAP_PROP_POS_FRAMES, i)
            ok, img = self.cap.read()
            if not ok or img is None:
                self.next = -1
                raise SequenceError(
                    f"camera {self.cam!r}: video {self.path} ends or breaks at frame {i} although it "
                    f"reports {self.count} frames (truncated?); re-encode it or select fewer frames"
                )
            self.next = i + 1
        if gray:
            return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def close(self):
        self.cap.release()


def _find_sources(root: Path, sub: str, names: list[str], kind: str, *, strict_extra: bool):
    """``{calibration name: source}`` for the cameras in ``names`` under ``root/sub``
    (folders of images, or for ``images`` also ``videos/<cam>.<ext>``)."""
    folder = root / sub
    entries = {}
    if folder.is_dir():
        for p in folder.iterdir():
            if p.is_dir():
                entries[p.name] = ("dir", p)
    if sub == "images" and (root / "videos").is_dir():
        for p in (root / "videos").iterdir():
            if p.is_file() and p.suffix.lower() in _VIDEO_EXT and p.stem not in entries:
                entries[p.stem] = ("video", p)
    by_norm = {}
    for key in entries:
        by_norm.setdefault(_norm(key), []).append(key)
    found, used = {}, set()
    for cam in names:
        key = cam if cam in entries else None
        if key is None:
            cands = by_norm.get(_norm(cam), [])
            if len(cands) > 1:
                raise SequenceError(f"camera {cam!r}: several {kind} sources match it ({sorted(cands)}); rename them to the calibration name")
            key = cands[0] if cands else None
        if key is not None:
            found[cam] = entries[key]
            used.add(key)
    if strict_extra:
        extra = sorted(set(entries) - used, key=natural_key)
        if extra:
            raise SequenceError(
                f"{root}: {kind} for camera(s) {extra} but no such camera in the calibration "
                f"(cameras: {names}); add them to the calibration, remove them, or pass cameras=[...]"
            )
    return found


def _open_source(cam: str, entry, kind: str):
    typ, path = entry
    if typ == "dir":
        src = _ImageFiles(cam, path, kind)
        if src.count == 0:
            raise SequenceError(f"camera {cam!r}: {path} holds no image files ({', '.join(sorted(_IMAGE_EXT))})")
        return src
    return _VideoFile(cam, path, kind)


# --- size handling --------------------------------------------------------------------------
def _fit_plan(cam: Camera, shape: tuple[int, int], what: str) -> tuple[int, int] | None:
    """None when ``shape`` (h, w) equals the calibrated size, else the calibrated (h, w) to
    pad/crop to; raises on a gross mismatch."""
    h, w = shape
    W, H = cam.size
    if (w, h) == (W, H):
        return None
    ok = all(abs(a - b) <= max(_SIZE_SLACK_PX, _SIZE_SLACK_FRAC * b) for a, b in ((w, W), (h, H)))
    if not ok:
        raise SequenceError(
            f"camera {cam.name!r}: {what} are {w}x{h} but the calibration says {W}x{H}; resize the "
            "images to the calibrated size or scale the calibration (Camera.scaled) to the images"
        )
    acts = []
    for axis, a, b in (("columns", w, W), ("rows", h, H)):
        if a < b:
            acts.append(f"padded {b - a} {axis} of black at the {'right' if axis == 'columns' else 'bottom'}")
        elif a > b:
            acts.append(f"cropped {a - b} {axis} at the {'right' if axis == 'columns' else 'bottom'}")
    warnings.warn(
        f"camera {cam.name!r}: {what} are {w}x{h} but the calibration says {W}x{H}; "
        f"{' and '.join(acts)} of every frame (pixel coordinates unchanged)",
        stacklevel=4,
    )
    return (H, W)


def _fit(img: np.ndarray, target: tuple[int, int] | None) -> np.ndarray:
    if target is None:
        return img
    H, W = target
    out = np.zeros((H, W) + img.shape[2:], dtype=img.dtype)
    h, w = min(H, img.shape[0]), min(W, img.shape[1])
    out[:h, :w] = img[:h, :w]
    return out


# --- the sequence ------------------------------------------------------------------------------
@dataclass
class Sequence:
    """An opened sequence folder. Use :func:`open_sequence`.

    Fields:
        path: the sequence folder.
        cameras: list of C :class:`~mocap.camera.Camera`, natural name order.
        frame_numbers: (F,) int64 folder frame number of each selected frame.
        fps: frames per second (see ``fps_source``).
        fps_source: "meta.json", "video" or "default".
        meta: contents of meta.json ({} when absent).
        has_masks: True when masks are read (``use_masks`` and a masks/ folder).
        n_recorded: frames of the whole recording, selected or not (:meth:`recorded_frame`).
    """

    path: Path
    cameras: list[Camera]
    frame_numbers: np.ndarray
    fps: float
    fps_source: str
    meta: dict
    has_masks: bool
    _sources: list = field(repr=False)
    _mask_sources: list | None = field(repr=False)
    _fit_images: list = field(repr=False)
    _fit_masks: list | None = field(repr=False)
    _gt_joints: tuple | None = field(default=None, repr=False)
    _gt_angles: tuple | None = field(default=None, repr=False)
    n_recorded: int = 0

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def n_frames(self) -> int:
        return len(self.frame_numbers)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of every frame."""
        return self.cameras[0].size

    def __len__(self) -> int:
        return self.n_frames

    def _check(self, k: int) -> int:
        if not isinstance(k, (int, np.integer)) or not -self.n_frames <= k < self.n_frames:
            raise SequenceError(f"frame index {k!r} outside the sequence's {self.n_frames} selected frames (0..{self.n_frames - 1})")
        return int(self.frame_numbers[int(k)])

    def selected_index(self, n: int) -> int:
        """The selected frame whose folder number is ``n`` (the inverse of ``frame_numbers``;
        the ``frame`` column of the ground truth and of the results ``mocap track`` writes)."""
        hit = np.flatnonzero(self.frame_numbers == int(n))
        if not len(hit):
            raise SequenceError(
                f"frame {n} of {self.path} is not among the selected frames "
                f"({self.frame_numbers[0]}..{self.frame_numbers[-1]}); open the sequence with those frames")
        return int(hit[0])

    def frame(self, k: int) -> np.ndarray:
        """Images of selected frame ``k``: (C, H, W, 3) uint8 RGB."""
        return self._read(self._check(k))

    def _read(self, n: int) -> np.ndarray:
        return np.stack([_fit(src.read(int(n)), fit) for src, fit in zip(self._sources, self._fit_images)])

    def recorded_frame(self, n: int) -> np.ndarray:
        """Images of folder frame number ``n`` of the whole recording (0..n_recorded - 1),
        selected or not: (C, H, W, 3) uint8 RGB. For statistics of the static scene (the
        median background of the automatic start and of ``background_from_frames``), which
        a short selection in which the subject stays put would learn the subject into."""
        if not isinstance(n, (int, np.integer)) or not 0 <= n < self.n_recorded:
            raise SequenceError(f"frame number {n!r} outside the recording's {self.n_recorded} frames (0..{self.n_recorded - 1})")
        return self._read(n)

    def masks(self, k: int) -> np.ndarray | None:
        """Silhouettes of selected frame ``k``: (C, H, W) uint8 0 / 255, or None without masks."""
        n = self._check(k)
        if not self.has_masks:
            return None
        out = [_fit(src.read(n, gray=True), fit) for src, fit in zip(self._mask_sources, self._fit_masks)]
        return np.where(np.stack(out) > 127, 255, 0).astype(np.uint8)

    def background_images(self, max_images: int = 10) -> np.ndarray | None:
        """Images of the empty scene from ``background/<cam>/`` (recorded before or after
        the session with the same cameras): (N, C, H, W, 3) uint8 RGB with N the smallest
        count over the cameras (at most ``max_images``), or None without that folder."""
        found = _find_sources(self.path, "background", self.camera_names, "background", strict_extra=False)
        if not found:
            return None
        missing = [n for n in self.camera_names if n not in found]
        if missing:
            raise SequenceError(f"{self.path}: background/ has no folder for camera(s) {missing}; give every "
                                "camera images of the empty scene, or remove background/")
        srcs = [_open_source(n, found[n], "background") for n in self.camera_names]
        try:
            n = min(min(s.count for s in srcs), int(max_images))
            out = []
            for i in range(n):
                imgs = []
                for cam, src in zip(self.cameras, srcs):
                    img = src.read(i)
                    imgs.append(_fit(img, _fit_plan(cam, img.shape[:2], "background images")))
                out.append(np.stack(imgs))
        finally:
            for s in srcs:
                s.close()
        return np.stack(out)

    def __iter__(self):
        """Yields the images (C, H, W, 3) of every selected frame in order."""
        for k in range(self.n_frames):
            yield self.frame(k)

    def _aligned(self, data):
        if data is None:
            return None
        values, frames = data
        index = {int(f): i for i, f in enumerate(frames)}
        rows = np.array([index.get(int(f), -1) for f in self.frame_numbers])
        out = {}
        for name, v in values.items():
            a = np.full((self.n_frames,) + v.shape[1:], np.nan)
            a[rows >= 0] = v[rows[rows >= 0]]
            out[name] = a
        return out

    @property
    def ground_truth_joints(self) -> dict[str, np.ndarray] | None:
        """name -> (F, 3) metres for the selected frames (NaN where absent), or None."""
        return self._aligned(self._gt_joints)

    @property
    def ground_truth_angles(self) -> dict[str, np.ndarray] | None:
        """name -> (F,) degrees for the selected frames (NaN where absent), or None."""
        return self._aligned(self._gt_angles)

    def close(self) -> None:
        for src in self._sources + (self._mask_sources or []):
            src.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _calibration(root: Path) -> list[Camera]:
    has = (root / "calibration.toml").is_file() or any(root.glob("*.toml")) or (root / "intri.yml").is_file()
    if not has:
        raise SequenceError(
            f"{root}: no calibration (expected calibration.toml, or intri.yml + extri.yml); "
            "put the cameras' calibration into the sequence folder"
        )
    try:
        return load_calibration(root)
    except CalibrationError:
        raise
    except ValueError as exc:  # e.g. CameraError
        raise SequenceError(f"{root}: calibration unusable: {exc}") from exc


def _select_frames(frames, total: int) -> np.ndarray:
    if frames is None:
        return np.arange(total, dtype=np.int64)
    if isinstance(frames, slice):
        if (frames.start is not None and not -total <= frames.start <= total) or (
            frames.stop is not None and not -total <= frames.stop <= total
        ):
            raise SequenceError(f"frames {frames} outside the sequence's {total} frames (0..{total - 1}); choose a range inside it")
        sel = np.arange(total, dtype=np.int64)[frames]
    elif isinstance(frames, range):
        sel = np.array(frames, dtype=np.int64)
    else:
        raise SequenceError(f"frames must be a slice or a range, got {type(frames).__name__}")
    if sel.size == 0:
        raise SequenceError(f"frames {frames} selects no frame of the sequence's {total} frames")
    if sel.min() < 0 or sel.max() >= total:
        raise SequenceError(f"frames {frames} outside the sequence's {total} frames (0..{total - 1}); choose a range inside it")
    return sel


def open_sequence(path, *, cameras=None, frames=None, use_masks: bool = False) -> Sequence:
    """Open a sequence folder (DESIGN section 5; layout in the module docstring).

    Args:
        path: the sequence folder.
        cameras: names of the calibration cameras to use (default: all).
        frames: a ``slice`` or ``range`` of folder frame numbers (default: all).
        use_masks: read ``masks/<cam>/`` too (then required for every camera).

    Raises:
        SequenceError: missing calibration, cameras without images (or image folders
            without calibration), frame counts that differ between cameras, unreadable
            images or videos, image sizes far from the calibration, a frame range outside
            the sequence.
        CalibrationError: a calibration file that does not parse.
    """
    root = Path(path)
    if not root.is_dir():
        raise SequenceError(f"{root}: not a folder; give the sequence folder (with calibration.toml and images/ or videos/)")
    cams = _calibration(root)
    if cameras is not None:
        wanted = [cameras] if isinstance(cameras, str) else list(cameras)
        unknown = [c for c in wanted if c not in {cam.name for cam in cams}]
        if unknown:
            raise SequenceError(f"cameras {unknown} are not in the calibration (it has {[c.name for c in cams]})")
        cams = [c for c in cams if c.name in wanted]
        if not cams:
            raise SequenceError("cameras= selects no camera")
    names = [c.name for c in cams]

    found = _find_sources(root, "images", names, "images", strict_extra=cameras is None)
    missing = [n for n in names if n not in found]
    if missing:
        raise SequenceError(
            f"{root}: camera(s) {missing} are in the calibration but have no images/<cam>/ folder or "
            "videos/<cam>.* file; add them, or pass cameras=[...] to leave those cameras out"
        )
    sources = []
    try:
        for n in names:
            sources.append(_open_source(n, found[n], "image"))
        counts = {n: s.count for n, s in zip(names, sources)}
        if len(set(counts.values())) != 1:
            raise SequenceError(
                f"{root}: cameras have different frame counts {counts}; every camera needs the same "
                "synchronised frames (trim the longer ones)"
            )
        total = next(iter(counts.values()))
        sel = _select_frames(frames, total)

        mask_sources, fit_masks = None, None
        if use_masks:
            mfound = _find_sources(root, "masks", names, "masks", strict_extra=False)
            mmissing = [n for n in names if n not in mfound]
            if mmissing:
                raise SequenceError(f"{root}: use_masks is set but camera(s) {mmissing} have no masks/<cam>/ folder; add the masks or drop use_masks")
            mask_sources = [_open_source(n, mfound[n], "mask") for n in names]
            mcounts = {n: s.count for n, s in zip(names, mask_sources)}
            bad = {n: c for n, c in mcounts.items() if c != total}
            if bad:
                raise SequenceError(f"{root}: masks/ frame counts {bad} differ from the {total} image frames; give one mask per frame")

        # the first selected frame of every camera fixes the image size and proves readability
        fit_images = [_fit_plan(cam, src.read(int(sel[0])).shape[:2], "images") for cam, src in zip(cams, sources)]
        if mask_sources is not None:
            fit_masks = [_fit_plan(cam, src.read(int(sel[0]), gray=True).shape[:2], "masks")
                         for cam, src in zip(cams, mask_sources)]
    except BaseException:
        for s in sources:
            s.close()
        raise
    sizes = {c.name: c.size for c in cams}
    if len(set(sizes.values())) != 1:
        raise SequenceError(
            f"{root}: cameras have different calibrated image sizes {sizes}; frames are batched "
            "(C, H, W): resize the images and scale the calibration, or select same-size cameras"
        )

    meta = {}
    if (root / "meta.json").is_file():
        try:
            meta = json.loads((root / "meta.json").read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise SequenceError(f"{root / 'meta.json'}: not valid JSON ({exc}); fix or remove it") from exc
        if not isinstance(meta, dict):
            raise SequenceError(f"{root / 'meta.json'}: must hold a JSON object")
    if "fps" in meta:
        try:
            fps, fps_source = float(meta["fps"]), "meta.json"
        except (TypeError, ValueError):
            raise SequenceError(f"{root / 'meta.json'}: fps must be a number, got {meta['fps']!r}") from None
        if not fps > 0:
            raise SequenceError(f"{root / 'meta.json'}: fps must be positive, got {fps}")
    elif any(s.fps for s in sources):
        fps, fps_source = float(next(s.fps for s in sources if s.fps)), "video"
    else:
        fps, fps_source = _DEFAULT_FPS, "default"

    from .evaluate import read_angles_csv, read_joints_csv

    gt = root / "ground_truth"
    gt_joints = read_joints_csv(gt / "joints.csv") if (gt / "joints.csv").is_file() else None
    gt_angles = read_angles_csv(gt / "angles.csv") if (gt / "angles.csv").is_file() else None

    return Sequence(
        path=root,
        cameras=cams,
        frame_numbers=sel,
        fps=fps,
        fps_source=fps_source,
        meta=meta,
        has_masks=mask_sources is not None,
        _sources=sources,
        _mask_sources=mask_sources,
        _fit_images=fit_images,
        _fit_masks=fit_masks,
        _gt_joints=gt_joints,
        _gt_angles=gt_angles,
        n_recorded=int(total),
    )
