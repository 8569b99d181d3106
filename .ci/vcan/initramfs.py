"""Writes a directory tree as an uncompressed newc cpio archive, the format Linux unpacks as
its initramfs. Stdlib only, so building the guest needs no `cpio` package. Owners are root,
times are zero (the archive is reproducible), and /dev/console is added as a device node:
without it the kernel starts /init with no console, and the guest's output is lost.

Usage: python initramfs.py SOURCE_DIR OUTPUT.cpio
"""

from __future__ import annotations

import os
import stat
import sys
from pathlib import Path
from typing import BinaryIO

_CONSOLE_MODE = stat.S_IFCHR | 0o600
_CONSOLE_RDEV = (5, 1)


def _write_entry(
    out: BinaryIO,
    ino: int,
    name: str,
    mode: int,
    data: bytes = b"",
    rdev: tuple[int, int] = (0, 0),
) -> None:
    encoded = name.encode() + b"\0"
    fields = (ino, mode, 0, 0, 1, 0, len(data), 0, 0, rdev[0], rdev[1], len(encoded), 0)
    out.write(b"070701" + b"".join(b"%08X" % f for f in fields) + encoded)
    out.write(b"\0" * (-(110 + len(encoded)) % 4))  # header + name padded to 4 bytes
    out.write(data)
    out.write(b"\0" * (-len(data) % 4))


def write_cpio(source: Path, output: Path) -> int:
    """Archives every file, directory and symlink under `source`; returns the entry count."""
    if not source.is_dir():
        raise NotADirectoryError(f"initramfs source is not a directory: {source}")
    paths = sorted(p for p in source.rglob("*"))
    ino = 0
    with output.open("wb") as out:
        for path in paths:
            ino += 1
            name = path.relative_to(source).as_posix()
            st = path.lstat()
            if stat.S_ISLNK(st.st_mode):
                _write_entry(out, ino, name, st.st_mode, os.readlink(path).encode())
            elif stat.S_ISDIR(st.st_mode):
                _write_entry(out, ino, name, st.st_mode)
            elif stat.S_ISREG(st.st_mode):
                _write_entry(out, ino, name, st.st_mode, path.read_bytes())
            else:
                raise ValueError(f"unsupported file type in initramfs source: {path}")
        if not (source / "dev").is_dir():
            ino += 1
            _write_entry(out, ino, "dev", stat.S_IFDIR | 0o755)
        ino += 1
        _write_entry(out, ino, "dev/console", _CONSOLE_MODE, rdev=_CONSOLE_RDEV)
        _write_entry(out, 0, "TRAILER!!!", 0)
    return ino


def main(argv: list[str]) -> int:
    if len(argv) != 3:
        print(f"usage: {argv[0]} SOURCE_DIR OUTPUT.cpio", file=sys.stderr)
        return 2
    try:
        count = write_cpio(Path(argv[1]), Path(argv[2]))
    except (OSError, ValueError) as exc:
        print(f"initramfs: {exc}", file=sys.stderr)
        return 1
    print(f"initramfs: {count} entries -> {argv[2]}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
