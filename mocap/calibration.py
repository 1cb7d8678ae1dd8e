"""Reading and writing multi-camera calibration files (DESIGN section 5).

Two formats are read:

* Pose2Sim / anipose TOML: one table per camera with ``name``, ``size`` (width, height),
  ``matrix`` (3x3 K), ``distortions`` (OpenCV k1, k2, p1, p2[, k3]), ``rotation``
  (Rodrigues vector, world to camera; a 3x3 matrix is accepted too), ``translation``
  (metres) and ``fisheye``. A top-level table is a camera when it has any of the camera keys;
  other tables (``[metadata]``, ...) are skipped. The camera's name is its ``name`` value,
  else the table's key.
* EasyMocap ``intri.yml`` / ``extri.yml`` (OpenCV FileStorage): ``names``, ``K_<cam>``,
  ``dist_<cam>``, ``R_<cam>`` (Rodrigues) or ``Rot_<cam>`` (3x3), ``T_<cam>``, and optional
  ``H_<cam>`` / ``W_<cam>`` image sizes. Pass either file of the pair or their folder. When a
  camera has no size, it is estimated as ``(2 cx + 1, 2 cy + 1)`` with a warning: give the
  sequence's images the final say (``Camera.with_size``).

Cameras come back in natural name order (``cam_2`` before ``cam_10``). Every problem with a
file raises :class:`CalibrationError` naming the file, the camera and the key.
:func:`save_calibration` writes the TOML format (the fisheye lens model is not supported
by :class:`~mocap.camera.Camera` and is refused on reading).
"""

from __future__ import annotations

import re
import tomllib
import warnings
from pathlib import Path

import numpy as np

from . import geometry
from .camera import Camera, CameraError

__all__ = ["CalibrationError", "load_calibration", "save_calibration", "natural_key"]

# rotation matrices read from files are checked to this tolerance: files store ~7-16 digits
_ROTATION_TOL = 1e-5

_TOML_CAMERA_KEYS = ("size", "matrix", "distortions", "rotation", "translation")
_EASYMOCAP_NAMES = ("intri.yml", "extri.yml")


class CalibrationError(ValueError):
    """A calibration file is unreadable or holds a malformed camera; the message names the
    file, the camera and the key."""


def natural_key(name: str) -> list:
    """Sort key that orders embedded numbers by value: ``cam_2`` < ``cam_10``."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", str(name))]


def load_calibration(path) -> list[Camera]:
    """Cameras of a calibration file: a Pose2Sim/anipose ``.toml``, or EasyMocap's
    ``intri.yml`` / ``extri.yml`` (either file, or the folder holding them; a folder with a
    single ``*.toml`` or a ``calibration.toml`` is read as TOML). Natural name order."""
    path = Path(path)
    if path.is_dir():
        path = _resolve_folder(path)
    if not path.exists():
        raise CalibrationError(f"{path}: calibration file not found; give a .toml file or EasyMocap intri.yml/extri.yml")
    if path.name in _EASYMOCAP_NAMES or path.suffix.lower() in (".yml", ".yaml"):
        cams = _load_easymocap(path)
    else:
        cams = _load_toml(path)
    if not cams:
        raise CalibrationError(f"{path}: no camera found in the file (a camera table needs size, matrix, distortions, rotation, translation)")
    names = [c.name for c in cams]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise CalibrationError(f"{path}: camera name(s) {dup} appear more than once; give each camera a unique name")
    return sorted(cams, key=lambda c: natural_key(c.name))


def _resolve_folder(folder: Path) -> Path:
    if (folder / "calibration.toml").exists():
        return folder / "calibration.toml"
    if (folder / "intri.yml").exists() or (folder / "extri.yml").exists():
        return folder / "intri.yml" if (folder / "intri.yml").exists() else folder / "extri.yml"
    tomls = sorted(folder.glob("*.toml"))
    if len(tomls) == 1:
        return tomls[0]
    raise CalibrationError(
        f"{folder}: no calibration found in this folder (expected calibration.toml, one *.toml, "
        f"or intri.yml + extri.yml); found {len(tomls)} .toml files — pass the file itself"
    )


# --- shared checks ------------------------------------------------------------------------
def _err(path: Path, cam: str, key: str, problem: str) -> CalibrationError:
    return CalibrationError(f"{path}: camera {cam!r}: key {key!r}: {problem}")


def _array(path: Path, cam: str, key: str, value, shapes: tuple) -> np.ndarray:
    """``value`` as a float64 array of one of ``shapes`` (flattened vectors accepted)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _err(path, cam, key, f"expected numbers of shape {' or '.join(map(str, shapes))}, got {value!r}") from None
    for shape in shapes:
        if arr.shape == shape or (len(shape) == 1 and arr.size == shape[0] and arr.ndim <= 2 and 1 in arr.shape):
            arr = arr.reshape(shape)
            break
    else:
        raise _err(path, cam, key, f"expected shape {' or '.join(map(str, shapes))}, got {arr.shape}; fix the file")
    if not np.all(np.isfinite(arr)):
        raise _err(path, cam, key, f"contains a non-finite value {arr.tolist()}; fix the file")
    return arr


def _rotation(path: Path, cam: str, key: str, value) -> np.ndarray:
    arr = _array(path, cam, key, value, ((3,), (3, 3)))
    if arr.shape == (3,):
        return geometry.exp_so3(arr)
    if not geometry.is_rotation(arr, tol=_ROTATION_TOL):
        det = float(np.linalg.det(arr))
        ortho = float(np.abs(arr.T @ arr - np.eye(3)).max())
        raise _err(path, cam, key, f"is not a rotation (max |R^T R - I| = {ortho:.3g}, det = {det:.6g}); it must be orthonormal with det +1")
    return arr


def _intrinsics(path: Path, cam: str, key: str, value) -> np.ndarray:
    K = _array(path, cam, key, value, ((3, 3),))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise _err(path, cam, key, f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
        raise _err(path, cam, key, f"is not an upper-triangular camera matrix with last row [0, 0, 1]: {K.tolist()}")
    return K


def _distortion(path: Path, cam: str, key: str, value) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise _err(path, cam, key, f"expected 4 or 5 numbers, got {value!r}") from None
    if arr.size not in (4, 5):
        raise _err(path, cam, key, f"needs 4 or 5 OpenCV values (k1, k2, p1, p2[, k3]), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise _err(path, cam, key, f"contains a non-finite value {arr.tolist()}; fix the file")
    return arr


def _size(path: Path, cam: str, key: str, value) -> tuple[int, int]:
    arr = _array(path, cam, key, value, ((2,),))
    if np.any(arr <= 0) or np.any(np.abs(arr - np.round(arr)) > 1e-6):
        raise _err(path, cam, key, f"must be two positive whole numbers (width, height), got {arr.tolist()}")
    return int(round(arr[0])), int(round(arr[1]))


def _camera(path: Path, cam: str, K, dist, R, t, size) -> Camera:
    try:
        return Camera(cam, K, dist, R, t, size)
    except CameraError as exc:  # checked above; kept so that nothing escapes unnamed
        raise CalibrationError(f"{path}: {exc}") from exc


# --- TOML ----------------------------------------------------------------------------------
def _load_toml(path: Path) -> list[Camera]:
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{path}: not valid TOML ({exc}); fix the file or re-export it") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read the file ({exc})") from exc
    cams = []
    for table, entry in data.items():
        if not isinstance(entry, dict) or not any(k in entry for k in _TOML_CAMERA_KEYS):
            continue  # [metadata] and other non-camera tables
        name = entry.get("name", table)
        if not isinstance(name, str) or not name:
            raise _err(path, str(table), "name", f"must be a non-empty string, got {name!r}")
        for key in _TOML_CAMERA_KEYS:
            if key not in entry:
                raise _err(path, name, key, f"missing; a camera table needs {', '.join(_TOML_CAMERA_KEYS)}")
        fisheye = entry.get("fisheye", False)
        if not isinstance(fisheye, bool):
            raise _err(path, name, "fisheye", f"must be true or false, got {fisheye!r}")
        if fisheye:
            raise _err(path, name, "fisheye", "the fisheye lens model is not supported; calibrate with the pinhole (OpenCV) model")
        cams.append(
            _camera(
                path,
                name,
                _intrinsics(path, name, "matrix", entry["matrix"]),
                _distortion(path, name, "distortions", entry["distortions"]),
                _rotation(path, name, "rotation", entry["rotation"]),
                _array(path, name, "translation", entry["translation"], ((3,),)),
                _size(path, name, "size", entry["size"]),
            )
        )
    return cams


def _toml_string(s: str) -> str:
    out = s.replace("\\", "\\\\").replace('"', '\\"')
    return '"' + "".join(c if c.isprintable() else f"\\u{ord(c):04x}" for c in out) + '"'


def _toml_float(x: float) -> str:
    # repr round-trips float64 exactly; TOML needs a '.' or exponent for a float
    s = repr(float(x))
    return s if any(c in s for c in ".eEn") else s + ".0"


def _toml_list(values) -> str:
    return "[ " + ", ".join(_toml_float(v) for v in values) + "]"


def save_calibration(path, cameras) -> Path:
    """Write ``cameras`` as a Pose2Sim/anipose TOML file (one table per camera, Rodrigues
    rotation, distortion with 5 values, full float64 precision) plus a ``[metadata]`` table.
    Returns the path. Reading it back with :func:`load_calibration` gives the same cameras."""
    path = Path(path)
    cams = list(cameras)
    if not cams:
        raise CalibrationError(f"{path}: no cameras to save")
    bare = re.compile(r"^[A-Za-z0-9_-]+$")
    lines = []
    for cam in cams:
        if not isinstance(cam, Camera):
            raise CalibrationError(f"{path}: expected mocap.Camera objects, got {type(cam).__name__}")
        key = cam.name if bare.match(cam.name) else _toml_string(cam.name)
        if cam.name == "metadata":
            raise CalibrationError(f"{path}: camera name 'metadata' collides with the metadata table; rename the camera")
        lines += [
            f"[{key}]",
            f"name = {_toml_string(cam.name)}",
            f"size = {_toml_list(cam.size)}",
            "matrix = [ " + ", ".join(_toml_list(row) for row in cam.K) + "]",
            f"distortions = {_toml_list(cam.dist)}",
            f"rotation = {_toml_list(cam.rvec)}",
            f"translation = {_toml_list(cam.t)}",
            "fisheye = false",
            "",
        ]
    lines += ["[metadata]", "adjusted = false", "error = 0.0", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


# --- EasyMocap (OpenCV FileStorage) --------------------------------------------------------
def _open_storage(path: Path):
    import cv2

    if not path.exists():
        raise CalibrationError(f"{path}: file not found; EasyMocap calibration needs intri.yml and extri.yml side by side")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # cv2 5.x surfaces its parse error as SystemError
        cause = exc.__cause__ or exc
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage YAML file ({cause}); fix or re-export it") from exc
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage YAML file")
    return fs


def _names(path: Path, fs) -> list[str] | None:
    node = fs.getNode("names")
    if node.empty():
        return None
    if not node.isSeq():
        raise CalibrationError(f"{path}: key 'names' must be a list of camera names")
    names = []
    for i in range(node.size()):
        item = node.at(i)
        names.append(item.string() if item.isString() else str(int(item.real())))
    return names


def _mat(path: Path, fs, cam: str, key: str, *, required: bool = True):
    node = fs.getNode(key)
    if node.empty():
        if required:
            raise _err(path, cam, key, "missing; EasyMocap files need K_, dist_ (intri.yml) and R_ or Rot_, T_ (extri.yml) for every name")
        return None
    if node.isReal() or node.isInt():
        return np.array([node.real()])
    mat = node.mat()
    if mat is None:
        raise _err(path, cam, key, "is not an OpenCV matrix (!!opencv-matrix with rows, cols, dt, data)")
    return np.asarray(mat, dtype=np.float64)


def _load_easymocap(path: Path) -> list[Camera]:
    folder = path.parent
    intri_path, extri_path = folder / "intri.yml", folder / "extri.yml"
    if path.name not in _EASYMOCAP_NAMES:
        raise CalibrationError(f"{path}: a YAML calibration must be EasyMocap's intri.yml or extri.yml")
    intri = _open_storage(intri_path)
    extri = _open_storage(extri_path)
    try:
        names = _names(intri_path, intri)
        if names is None:
            names = _names(extri_path, extri)
        if names is None:
            raise CalibrationError(f"{intri_path}: key 'names' missing (in both intri.yml and extri.yml); list the camera names")
        cams = []
        for cam in names:
            K = _intrinsics(intri_path, cam, f"K_{cam}", _mat(intri_path, intri, cam, f"K_{cam}"))
            dist = _distortion(intri_path, cam, f"dist_{cam}", _mat(intri_path, intri, cam, f"dist_{cam}"))
            rot = _mat(extri_path, extri, cam, f"Rot_{cam}", required=False)
            if rot is not None:
                R = _rotation(extri_path, cam, f"Rot_{cam}", rot)
            else:
                R = _rotation(extri_path, cam, f"R_{cam}", _mat(extri_path, extri, cam, f"R_{cam}"))
            t = _array(extri_path, cam, f"T_{cam}", _mat(extri_path, extri, cam, f"T_{cam}"), ((3,),))
            H = _mat(intri_path, intri, cam, f"H_{cam}", required=False)
            W = _mat(intri_path, intri, cam, f"W_{cam}", required=False)
            if H is not None and W is not None:
                size = _size(intri_path, cam, f"W_{cam}/H_{cam}", [float(W.ravel()[0]), float(H.ravel()[0])])
            else:
                size = (int(round(2 * K[0, 2] + 1)), int(round(2 * K[1, 2] + 1)))
                warnings.warn(
                    f"{intri_path}: camera {cam!r} has no H_{cam}/W_{cam}; image size estimated as "
                    f"{size[0]}x{size[1]} from the principal point — use Camera.with_size for the real size",
                    stacklevel=3,
                )
            cams.append(_camera(intri_path, cam, K, dist, R, t, size))
        return cams
    finally:
        intri.release()
        extri.release()
