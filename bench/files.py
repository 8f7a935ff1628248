"""The one atomic-write rule of the harness, checksums, and the versions we record.

Every file the harness writes (tables, part files, manifests, recordings, weights, reports, dataset
maps) goes through ``atomic_path``: the content is written to a temporary name in the same folder
(``.<name>.<pid>.<random>.tmp``), flushed and fsynced, renamed over the target, and the folder is
fsynced, so a crash or a full disk never leaves a half-written file under the real name. A failed
write removes its temporary file; a writer killed before it could do so leaves one, which the next
owner of the folder deletes (``remove_temporaries``).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import platform
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path
from typing import Any

#: Packages whose versions every manifest, weight card and dataset records.
VERSION_PACKAGES = ("explore-bench", "gtsam", "rerun-sdk", "numpy", "scipy", "numba", "torch", "pyarrow",
                    "typer", "rich")
TEMP_SUFFIX = ".tmp"


def temp_path(path: Path) -> Path:
    """A fresh temporary name beside ``path`` (same folder, so the rename is atomic)."""
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}{TEMP_SUFFIX}")


def fsync_dir(folder: Path) -> None:
    """Make a rename or a new file in ``folder`` durable."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:  # a platform without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s content to; on success it is fsynced and renamed
    into place (then the folder is fsynced); on any error it is removed and the error propagates."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    fsync_dir(path.parent)


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def atomic_write_text(path: Path | str, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def read_json(path: Path | str) -> Any:
    """The JSON value of the file ``path``; a file that is not JSON is a ValueError naming it (the
    decoder's own message names only a line and column)."""
    try:
        return json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON ({exc})".splitlines()[0]) from None


def atomic_write_json(path: Path | str, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def atomic_write_table(path: Path | str, table: Any) -> None:
    """A pyarrow table as a Parquet file."""
    import pyarrow.parquet as pq

    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def remove_temporaries(folder: Path) -> list[Path]:
    """Delete the temporary files of writers that died before renaming them (only call this while
    owning ``folder``, e.g. holding its lock). Returns what was removed."""
    removed = []
    for tmp in folder.rglob(f".*{TEMP_SUFFIX}"):
        if tmp.is_file():
            tmp.unlink()
            removed.append(tmp)
    return removed


def sha256_file(path: Path | str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def project_version() -> str:
    """explore-bench's version, with the git commit when run from a checkout ("0.1.0+g1a2b3c4",
    "+dirty" when the checkout has changes)."""
    import subprocess

    try:
        version = metadata.version("explore-bench")
    except metadata.PackageNotFoundError:
        version = "unknown"
    root = Path(__file__).resolve().parents[1]
    if (root / ".git").exists():
        try:
            commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True, timeout=5).stdout.strip()
            dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            commit, dirty = "", ""
        if commit:
            version += f"+g{commit}" + (".dirty" if dirty else "")
    return version


def hash_files(files: list[Path], root: Path) -> str:
    """SHA-256 over ``files`` by their path relative to ``root`` and their content (a file that
    cannot be read is left out): the one code-identity hash (the science core's, a plugin's)."""
    h = hashlib.sha256()
    for f in sorted(files):
        try:
            data = f.read_bytes()
        except OSError:
            continue
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + hashlib.sha256(data).digest())
    return h.hexdigest()


@functools.cache
def core_fingerprint() -> str:
    """The science core's identity: ``hash_files`` over every file of ``explore/`` (sources and the
    shipped weights, which decide the learned policies' trials): it changes with any edit there,
    numbers-changing or not."""
    import explore

    root = Path(explore.__file__).resolve().parent
    return hash_files([f for f in root.rglob("*") if f.is_file() and "__pycache__" not in f.parts], root)


def versions() -> dict[str, str]:
    """Python, the platform, the versions of ``VERSION_PACKAGES`` and the science core's
    (``explore.CORE_VERSION`` and ``core_fingerprint``)."""
    from explore import CORE_VERSION

    out = {"python": platform.python_version(), "platform": platform.platform(), "project": project_version(),
           "core": str(CORE_VERSION), "core_fingerprint": core_fingerprint()}
    for p in VERSION_PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "not installed"
    return out
