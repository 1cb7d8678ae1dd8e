"""Test doubles of a ``mocap.Sequence``."""

import numpy as np


class _MasksOf:
    """``seq`` with its ``masks(f)`` replaced by :meth:`masks`; everything else passed on."""

    def __init__(self, seq):
        self._seq = seq

    def __getattr__(self, name):
        return getattr(self._seq, name)


class UnreadableMasks(_MasksOf):
    """``seq`` with the masks of frame ``bad`` unreadable (as a truncated or corrupt file)."""

    def __init__(self, seq, bad: int, message: str):
        super().__init__(seq)
        self._bad, self._message = bad, message

    def masks(self, f):
        if f == self._bad:
            raise OSError(self._message)
        return self._seq.masks(f)


class CorruptedMask(_MasksOf):
    """``seq`` with the mask of camera ``cam`` in frame ``bad`` row-shifted sideways by
    ``shift`` pixels (a corrupted image of the paper's Fig. 33 that still overlaps the
    person: its agreement with the prediction stays above ``camera_min_iou``)."""

    def __init__(self, seq, bad: int, cam: int, shift: int):
        super().__init__(seq)
        self._bad, self._cam, self._shift = bad, cam, shift

    def masks(self, f):
        m = self._seq.masks(f)
        if f == self._bad:
            m = m.copy()
            m[self._cam] = np.roll(m[self._cam], self._shift, axis=1)
        return m
