"""A small real filesystem for the tests of a full disk: a tmpfs of a few MiB mounted in a
tmp dir (needs root with mount rights, as on the CI machine), with a filler file that takes
every free byte (``fill``) and gives them back (``free``).

Why tmpfs: the kernel itself answers ENOSPC, as on a real full disk, and the space returns
the moment the filler goes, so recovery is tested as it happens. RLIMIT_FSIZE was the other
candidate, but it limits each file of the process (the server's log too), not the disk, and
it answers EFBIG, which SQLite reports as an I/O error, not as a full disk.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest


@dataclass
class Disk:
    """A mounted tmpfs: ``path`` is its root."""

    path: Path

    @property
    def filler(self) -> Path:
        return self.path / "filler"

    def fill(self) -> int:
        """Take every free byte; the bytes taken."""
        taken = 0
        with self.filler.open("ab", buffering=0) as f:
            for size in (1 << 20, 1 << 16, 1 << 12, 1 << 9, 1):
                block = b"\0" * size
                while True:
                    try:
                        wrote = f.write(block)
                    except OSError:
                        break
                    taken += wrote or 0
                    if wrote != size:
                        break
        return taken

    def free(self) -> None:
        """Give the filler's bytes back."""
        self.filler.unlink(missing_ok=True)

    def available(self) -> int:
        st = os.statvfs(self.path)
        return st.f_bavail * st.f_frsize


@contextlib.contextmanager
def small_disk(tmp: Path, size: str = "4m") -> Iterator[Disk]:
    """A tmpfs of ``size`` at ``tmp/disk`` for the duration (skips when this machine
    does not let the tests mount one: that needs root and CAP_SYS_ADMIN)."""
    where = tmp / "disk"
    where.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size},mode=0700", "tmpfs", str(where)],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a {size} tmpfs here (needs root): {done.stderr.strip()}")
    try:
        yield Disk(where)
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True, check=False)
