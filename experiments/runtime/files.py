"""The output folder of a command (checked, locked against a second writer) and its files,
written atomically: text, strict JSON (no NaN; non-finite numbers written as null and listed),
arrays and figures."""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import tempfile
import time
from pathlib import Path

from experiments.runtime.errors import UserError
from experiments.runtime.provenance import PROVENANCE_KEY, provenance


LOCK_NAME = ".hydrojax.lock"


NON_FINITE_KEY = "non_finite"  # results.json: dotted paths of the numbers written as null


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    return True


def prepare_out_file(path, flag: str) -> Path:
    """An output file's path, its folder created and checked as ``prepare_out`` checks ``--out``;
    ``UserError`` naming ``flag`` when the path is a folder. Call before any computation."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{flag} {path}: is a folder, expected a file name")
    parent = path.parent if str(path.parent) else Path(".")
    try:
        prepare_out(parent, flag)
    except UserError as err:
        reason = str(err)[len(f"{flag} {parent}: "):]
        raise UserError(f"{flag} {path}: its folder {parent} {reason}") from None
    return path


def prepare_out(path, flag: str = "--out") -> Path:
    """The output folder, created if need be; ``UserError`` naming ``flag`` when it is a file,
    cannot be created, or cannot be written to. Call before any computation."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UserError(f"{flag} {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(f"{flag} {out}: cannot create the folder ({err.strerror or err})") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise UserError(f"{flag} {out}: cannot write in the folder ({err.strerror or err})") from None
    return out


def program(command: str) -> str:
    """How a command is typed: ``hydrojax tune`` for a command name, a study's ``python -m ...`` as
    it is."""
    return command if " " in command else f"hydrojax {command}"


@contextlib.contextmanager
def locked_out(path, command: str, flag: str = "--out", lock_name: str = LOCK_NAME):
    """``prepare_out`` and an exclusive lock on it for the duration: a second run on the same folder
    is refused with a ``UserError``; a lock left by a process that no longer runs is taken over.
    command: a ``hydrojax`` command's name or a study's program (``program``)."""
    out = prepare_out(path, flag)
    lock = out / lock_name
    me = {"pid": os.getpid(), "host": socket.gethostname(), "command": command, "prog": program(command),
          "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    if lock.is_dir() or lock.is_symlink() and not lock.exists():
        raise UserError(f"{flag} {out}: {lock} is a {'folder' if lock.is_dir() else 'broken link'}, not a lock "
                        f"hydrojax wrote; remove it or choose another {flag}")
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                other = json.loads(lock.read_text())
                pid, host = int(other.get("pid", -1)), str(other.get("host", ""))
            except (OSError, ValueError, TypeError, AttributeError):
                other, pid, host = {}, -1, ""
            if host == me["host"] and _pid_alive(pid) or host not in ("", me["host"]):
                raise UserError(
                    f"{flag} {out}: in use by another run ({other.get('prog') or program(str(other.get('command', '?')))}, pid {pid}"
                    f"{' on ' + host if host != me['host'] else ''}, since {other.get('started', '?')}); wait for it "
                    f"to finish or choose another {flag} (remove {lock} if that run is gone)") from None
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()  # stale: its process is gone
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        break
    else:
        raise UserError(f"{flag} {out}: could not take the lock {lock}")
    try:
        yield out
    finally:
        with contextlib.suppress(OSError, ValueError):
            if json.loads(lock.read_text()).get("pid") == me["pid"]:
                lock.unlink()


@contextlib.contextmanager
def atomic_path(path):
    """A temporary path beside ``path`` to write to; on success it is fsynced and renamed over
    ``path`` (``os.replace``), so readers see the old file or the new one, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it private; a result file is not
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes(path, data: bytes) -> str:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return str(path)


def write_text(path, text: str) -> str:
    return write_bytes(path, text.encode())


def strict(obj, where: str = "", bad: list | None = None):
    """``obj`` as strict-JSON values: numpy / JAX arrays and scalars to lists and numbers,
    non-finite floats to None, their dotted paths appended to ``bad``."""
    bad = [] if bad is None else bad
    if isinstance(obj, dict):
        return {str(k): strict(v, f"{where}.{k}" if where else str(k), bad) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v, f"{where}[{i}]", bad) for i, v in enumerate(obj)]
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return obj
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        bad.append(where)
        return None
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):  # numpy / JAX array or scalar
        return strict(obj.tolist(), where, bad)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{where}: {type(obj).__name__} is not JSON-serialisable")


def write_json(path, doc, indent=2, *, with_provenance: bool = False) -> list:
    """Atomic strict-JSON write of ``doc``; a dict gets ``NON_FINITE_KEY``: the dotted paths of
    the non-finite numbers written as null ([] when none), and with ``with_provenance`` a
    ``PROVENANCE_KEY`` block (``provenance()``: command line, commit, machine, date). Returns that
    list."""
    bad: list = []
    clean = strict(doc, "", bad)
    if isinstance(clean, dict):
        clean[NON_FINITE_KEY] = bad
        if with_provenance:
            clean[PROVENANCE_KEY] = provenance()
    write_text(path, json.dumps(clean, indent=indent, allow_nan=False) + "\n")
    return bad


def save_npz(path, **arrays) -> str:
    """Atomic ``numpy.savez`` of ``arrays`` to ``path``."""
    import numpy as np

    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)
    return str(path)


def save_figure(fig, path, **kw) -> str:
    """``fig.savefig`` through a temporary file and a rename (the format from the suffix)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", **kw)
    return str(path)
