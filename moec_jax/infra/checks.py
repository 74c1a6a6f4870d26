"""Up-front checks for command lines: every one raises ``ValueError`` with one line naming the bad value
and what is allowed, and none of them writes anything (a CLI turns the error into ``ap.error``, exit 2,
before any compile or long work).
"""
from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

MAX_SEED = 2**31 - 1
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def _existing_ancestor(p: Path) -> Path:
    p = p.absolute()
    while not p.exists():
        p = p.parent
    return p


def _probe(folder: Path) -> str | None:
    """Why nothing can be written in the existing directory ``folder`` (None: it can).  Creates and removes
    a temporary directory there: permission bits and ``os.access`` say yes for root on read-only or virtual
    file systems (``/proc``), where only a real write tells."""
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".moec_probe_", dir=folder))
    except OSError as e:
        return e.strerror or type(e).__name__
    return None


def writable_dir(path, what: str = "--out") -> Path:
    """``path`` is (or can be made as) a writable directory: not a file, and its nearest existing
    ancestor is a directory in which something can really be written (probed with a temporary directory
    that is removed at once).  Nothing is left behind."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ValueError(f"{what}={str(path)!r} is a file, not a directory")
    anc = _existing_ancestor(p)
    if not anc.is_dir():
        raise ValueError(f"{what}={str(path)!r}: {str(anc)!r} is a file, so no directory can be made there")
    why = None if os.access(anc, os.W_OK | os.X_OK) else "Permission denied"
    why = why or _probe(anc)
    if why is not None:
        raise ValueError(f"{what}={str(path)!r}: nothing can be written in {str(anc)!r} ({why})")
    return p


def writable_file(path, what: str = "--out", suffix: str | None = None) -> Path:
    """``path`` can be written as a file: not a directory, its folder can be made, right suffix."""
    p = Path(path)
    if suffix is not None and p.suffix != suffix:
        raise ValueError(f"{what}={str(path)!r} must end in {suffix}")
    if p.is_dir():
        raise ValueError(f"{what}={str(path)!r} is a directory, not a file")
    writable_dir(p.parent if str(p.parent) else Path("."), what=f"{what} (its folder)")
    if p.exists() and not os.access(p, os.W_OK):
        raise ValueError(f"{what}={str(path)!r} is not writable")
    return p


def seed(value: int, what: str = "--seed") -> int:
    """A PRNG seed in ``[0, 2**31 - 1]``."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_SEED:
        raise ValueError(f"{what}={value!r} must be an integer in [0, {MAX_SEED}]")
    return value


def name(value: str, what: str = "--name") -> str:
    """A plain directory name (letters, digits, '.', '_', '-'; not '.' or '..'; no separators)."""
    if not isinstance(value, str) or not _NAME.match(value) or value in (".", ".."):
        raise ValueError(f"{what}={value!r} must be a plain directory name (letters, digits, '.', '_', '-', "
                         "starting with a letter or digit)")
    return value


def memory_bytes() -> int:
    """Physical memory of this machine (0 if unknown)."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 0


def world_batch(n: int, bytes_per_world: int, what: str = "tasks x trials",
                hint: str = "use fewer trials or tasks") -> int:
    """Refuse a batch of ``n`` worlds whose estimated memory exceeds half of this machine's (``hint``: what
    to change, ending the message)."""
    total, have = n * bytes_per_world, memory_bytes()
    if have and total > have // 2:
        raise ValueError(f"{what} = {n} worlds need about {total / 2**30:.1f} GiB "
                         f"({bytes_per_world / 2**20:.2f} MiB per world); this machine has {have / 2**30:.1f} GiB: "
                         + hint)
    return n


def outputs(ap, dirs: dict | None = None, files: dict | None = None) -> None:
    """The one output check of a command line, before any work: every ``{flag: path}`` of ``dirs`` can be
    made as a writable directory and every ``{flag: path or (path, suffix)}`` of ``files`` written as a file
    (None: not given, skipped); otherwise ``ap.error`` (exit 2, one line naming the flag and the path)."""
    try:
        for flag, path in (dirs or {}).items():
            if path is not None:
                writable_dir(path, flag)
        for flag, spec in (files or {}).items():
            path, suffix = spec if isinstance(spec, tuple) else (spec, None)
            if path is not None:
                writable_file(path, flag, suffix=suffix)
    except ValueError as e:
        ap.error(str(e))
