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
