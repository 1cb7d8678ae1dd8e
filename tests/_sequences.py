"""Test doubles of a ``mocap.Sequence``."""


class UnreadableMasks:
    """``seq`` with the masks of frame ``bad`` unreadable (as a truncated or corrupt file)."""

    def __init__(self, seq, bad: int, message: str):
        self._seq, self._bad, self._message = seq, bad, message

    def __getattr__(self, name):
        return getattr(self._seq, name)

    def masks(self, f):
        if f == self._bad:
            raise OSError(self._message)
        return self._seq.masks(f)


class CorruptedMask:
    """``seq`` with the mask of camera ``cam`` in frame ``bad`` row-shifted sideways by
    ``shift`` pixels (a corrupted image of the paper's Fig. 33 that still overlaps the
    person: its agreement with the prediction stays above ``camera_min_iou``)."""

    def __init__(self, seq, bad: int, cam: int, shift: int):
        self._seq, self._bad, self._cam, self._shift = seq, bad, cam, shift

    def __getattr__(self, name):
        return getattr(self._seq, name)

    def masks(self, f):
        import numpy as np

        m = self._seq.masks(f)
        if f == self._bad:
            m = m.copy()
            m[self._cam] = np.roll(m[self._cam], self._shift, axis=1)
        return m
