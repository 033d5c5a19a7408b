"""What every ``hydrojax`` command shares to fail cleanly: user errors, exit codes, the output
folder (checked, locked), atomic writes, strict JSON, and memory estimates.

User errors. A bad input (a file missing or malformed, a config key or flag out of range, a
checkpoint that is not this run's) is a ``UserError``: ``experiments.cli.main`` prints it as one
line ``hydrojax <command>: <file/key/flag>: <reason>`` on stderr and exits 2, without a
traceback. Anything else is a bug and keeps its traceback. Loaders outside ``experiments``
raise ``ValueError`` / ``OSError`` naming the key; a command turns them into ``UserError`` with
``user_errors()`` around its loading stage only (never around the computation, so an internal
``ValueError`` is not passed off as the user's).

Exit codes (``EXIT_HELP`` is the text the commands' ``--help`` shows).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import tempfile
import time
from pathlib import Path

EXIT_OK = 0
EXIT_FAILED = 1  # a check failed (validate)
EXIT_USAGE = 2  # bad input: one line naming the file, key or flag
EXIT_DIVERGED = 3  # the results are written, but the run diverged
EXIT_INTERRUPTED = 130  # Ctrl-C (SIGINT)
EXIT_TERMINATED = 143  # SIGTERM (128 + 15, as a shell reports it)


def exit_help(diverged: str | None = "the run diverged") -> str:
    """The 'exit status' paragraph of a command's --help; ``diverged``: what exit 3 means there
    (None: the command has no exit 3)."""
    parts = ["0 done", "2 bad input (one line on stderr naming the file, key or flag)"]
    if diverged:
        parts.append(f"3 {diverged} (its results are still written, non-finite numbers as null)")
    parts.append("130 interrupted (Ctrl-C), 143 terminated (SIGTERM)")
    return "exit status: " + "; ".join(parts) + "."


EXIT_HELP = exit_help()

LOCK_NAME = ".hydrojax.lock"
NON_FINITE_KEY = "non_finite"  # results.json: dotted paths of the numbers written as null


class UserError(ValueError):
    """A bad input the user can fix; the message names the file, key or flag and the reason."""


class Interrupted(Exception):
    """A command stopped by Ctrl-C after saving what it could; the message says how to go on."""


def _describe(err: BaseException) -> str:
    """One line for an OSError / ValueError raised by a loader."""
    if isinstance(err, OSError) and err.filename is not None:
        return f"{err.filename}: {err.strerror or type(err).__name__}"
    if isinstance(err, UnicodeDecodeError):
        return f"not a text file ({err.reason} at byte {err.start})"
    text = str(err).strip() or type(err).__name__
    return " ".join(text.split())


@contextlib.contextmanager
def user_errors(prefix: str | None = None):
    """Turn ``ValueError`` / ``OSError`` raised inside into ``UserError`` (``prefix: `` added when
    given). Put it around loading and checking inputs only."""
    try:
        yield
    except UserError as err:
        raise (UserError(f"{prefix}: {err}") if prefix else err) from None
    except (ValueError, OSError) as err:
        text = _describe(err)
        raise UserError(f"{prefix}: {text}" if prefix else text) from None


# --- numbers given on the command line -----------------------------------------------------

def check_flag(flag: str, value, ok: bool, what: str):
    """``value`` unless ``ok`` is false: then ``UserError('--flag: what, got value')``."""
    if not ok:
        raise UserError(f"{flag}: {what}, got {value!r}")
    return value


MAX_INT = 2**31 - 1  # the largest count or seed a flag or config key takes (XLA's loops and shapes are int32)


def positive_int(flag: str, value, allow_none: bool = True, most: int = MAX_INT):
    if value is None and allow_none:
        return None
    check_flag(flag, value, isinstance(value, int) and value >= 1, "must be an integer >= 1")
    return check_flag(flag, value, value <= most, f"must be at most {most}")


def int_flag(flag: str, value, least: int = 0, most: int = MAX_INT):
    """``value`` when it is an integer in [least, most], else ``UserError`` naming ``flag``."""
    check_flag(flag, value, isinstance(value, int) and not isinstance(value, bool), "must be an integer")
    check_flag(flag, value, value >= least, f"must be >= {least}")
    return check_flag(flag, value, value <= most, f"must be at most {most}")


def number_flag(flag: str, value, *, least: float | None = None, above: float | None = None,
                most: float | None = None):
    """``value`` when it is a finite number, >= ``least``, > ``above`` and <= ``most`` (those
    given), else ``UserError`` naming ``flag`` (nan and inf never pass)."""
    if value is None:
        return None
    check_flag(flag, value, isinstance(value, (int, float)) and math.isfinite(value), "must be a finite number")
    if least is not None:
        check_flag(flag, value, value >= least, f"must be >= {least:g}")
    if above is not None:
        check_flag(flag, value, value > above, f"must be > {above:g}")
    if most is not None:
        check_flag(flag, value, value <= most, f"must be <= {most:g}")
    return value


def horizon_flag(flag: str, value, L: float, zero_means: str = "all of the task"):
    """[s] a horizon flag: 0 (``zero_means``) or a finite number of seconds of at least one control
    period ``L``; ``UserError`` naming ``flag`` otherwise."""
    number_flag(flag, value, least=0.0)
    if 0 < value < L:
        raise UserError(f"{flag}: {value:g} s is shorter than one control period (controller.L = {L * 1e3:g} ms); "
                        f"give at least {L:g} s, or 0 for {zero_means}")
    return value


# --- the output folder ---------------------------------------------------------------------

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


# --- atomic writes ---------------------------------------------------------------------------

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


def write_json(path, doc, indent=2, with_provenance: bool = False) -> list:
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


# --- where a result comes from --------------------------------------------------------------

PROVENANCE_KEY = "provenance"  # a command's results JSON: what produced it, where and when
_COMMAND = {"line": None}


def set_command_line(line: str | None) -> None:
    """The command line of the running command (``experiments.cli.run_command`` sets it), for
    ``provenance``."""
    _COMMAND["line"] = line


def _git(*args) -> str | None:
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        r = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux, else ``platform.processor()``), or 'unknown'."""
    import platform

    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return " ".join(line.split(":", 1)[1].split())
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def provenance() -> dict:
    """What produced a result, where and when: the command line, the source's git commit (None
    outside a checkout) and whether the checkout had uncommitted changes, the CPU model and its
    core count, the Python and JAX versions, and the UTC date and time."""
    import platform
    import sys

    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    jax = sys.modules.get("jax")
    return {"command": _COMMAND["line"], "commit": commit, "dirty": bool(status) if commit else None,
            "cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
            "jax": getattr(jax, "__version__", None),
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


# --- memory ----------------------------------------------------------------------------------

def available_memory() -> int | None:
    """[bytes] memory available to new allocations (Linux MemAvailable), None when unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def fmt_bytes(b: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(b) < 1000 or unit == "PB":
            return f"{b:.3g} {unit}"
        b /= 1000.0


def check_memory(nbytes: float, what: str, hint: str, available: int | None = None) -> None:
    """``UserError`` when ``nbytes`` of arrays would not fit in the available memory; ``what``
    names the task and its size, ``hint`` the keys that shrink it."""
    avail = available_memory() if available is None else available
    if avail is not None and nbytes > avail:
        raise UserError(f"{what}: needs about {fmt_bytes(nbytes)} of arrays, more than the "
                        f"{fmt_bytes(avail)} of memory available; {hint}")


# --- what to print on Ctrl-C -----------------------------------------------------------------

_HINT = {"fn": None}


def set_interrupt_hint(fn) -> None:
    """``fn() -> str``: what ``experiments.cli`` prints after 'interrupted' (how to resume)."""
    _HINT["fn"] = fn


def interrupt_hint() -> str:
    fn, _HINT["fn"] = _HINT["fn"], None
    if fn is None:
        return ""
    try:
        return fn() or ""
    except Exception:  # noqa: BLE001 - a hint must never mask the interrupt
        return ""


__all__ = ["UserError", "Interrupted", "user_errors", "check_flag", "positive_int", "int_flag", "number_flag",
           "horizon_flag", "MAX_INT", "program", "prepare_out", "prepare_out_file", "locked_out",
           "atomic_path", "save_npz", "write_bytes", "write_text", "write_json", "strict", "save_figure", "available_memory",
           "check_memory", "set_interrupt_hint", "interrupt_hint", "EXIT_OK", "EXIT_FAILED", "EXIT_USAGE",
           "EXIT_DIVERGED", "EXIT_INTERRUPTED", "EXIT_TERMINATED", "EXIT_HELP", "exit_help", "NON_FINITE_KEY", "PROVENANCE_KEY", "provenance",
           "set_command_line", "cpu_model"]
