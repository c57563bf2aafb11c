"""Advisory locks that keep a second daemon off a rig it does not own.

Every backend that talks to hardware takes one before it sends anything:

* serial: pyserial's ``exclusive=True`` (``flock`` on the tty) and ``TIOCEXCL``
  (:mod:`hal.serial`);
* DAQ: :func:`lock_fd` on the comedi device's descriptor (:mod:`hal.daq`);
* CAN: a :class:`LockFile` per interface, channel and node id in :func:`lock_dir`
  (:mod:`hal.can`), since a bus has no descriptor to lock; daemons on other hosts are
  seen on the bus instead (``CanRig`` listens for their commands before it starts).

``flock`` locks belong to the open file description: they go away when the process
exits, however it exits (a SIGKILLed daemon leaves no stale lock).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import tempfile
from pathlib import Path

from hal.base import HalOpenError

_BUSY = (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES)


def lock_fd(fd: int, what: str) -> None:
    """Take an exclusive, non-blocking ``flock`` on ``fd``.

    Raises
    ------
    HalOpenError
        Another process holds it (``what`` names the device in the message).
    """
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        if e.errno in _BUSY:
            raise HalOpenError(f"{what} is in use by another process (exclusive lock held;"
                               " is another maglev-rt daemon running on this rig?)") from e
        raise HalOpenError(f"cannot lock {what}: {e}") from e


def lock_dir() -> Path:
    """Where lock files go: ``$XDG_RUNTIME_DIR``, else ``/run/lock``, else the temp dir
    (the first that is a writable directory)."""
    for d in (os.environ.get("XDG_RUNTIME_DIR"), "/run/lock", tempfile.gettempdir()):
        if d and os.path.isdir(d) and os.access(d, os.W_OK | os.X_OK):
            return Path(d)
    return Path(tempfile.gettempdir())


class LockFile:
    """An exclusive ``flock`` on a file named after what it guards.

    Parameters
    ----------
    name : what is guarded, e.g. ``"can-socketcan-can0-node1"`` (other characters than
        letters, digits, ``.``, ``_`` and ``-`` become ``_``); the file is in :func:`lock_dir`.
    """

    def __init__(self, name: str) -> None:
        safe = re.sub(r"[^A-Za-z0-9._-]", "_", name)
        self.path = lock_dir() / f"maglev-rt-{safe}.lock"
        self._fd: int | None = None

    def acquire(self, what: str) -> None:
        """Take the lock (idempotent); :class:`HalOpenError` if another process holds it."""
        if self._fd is not None:
            return
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as e:
            raise HalOpenError(f"cannot create the lock file {self.path} for {what}: {e}") from e
        try:
            lock_fd(fd, f"{what} (lock file {self.path})")
        except HalOpenError:
            os.close(fd)
            raise
        with contextlib.suppress(OSError):  # who holds it, for a human looking
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd

    def release(self) -> None:
        """Drop the lock (the file stays: removing it would race with a new holder)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)
