"""How every ``hydrojax`` command fails cleanly: user errors, exit codes, the checks of flags,
memory estimates and the interrupt hint.

User errors. A bad input (a file missing or malformed, a config key or flag out of range, a
checkpoint that is not this run's) is a ``UserError``: ``experiments.commands.cli.main`` prints it as one
line ``hydrojax <command>: <file/key/flag>: <reason>`` on stderr and exits 2, without a
traceback. Anything else is a bug and keeps its traceback. Loaders outside ``experiments``
raise ``ValueError`` / ``OSError`` naming the key; a command turns them into ``UserError`` with
``user_errors()`` around its loading stage only (never around the computation, so an internal
``ValueError`` is not passed off as the user's).

Exit codes (``EXIT_HELP`` is the text the commands' ``--help`` shows).
"""

from __future__ import annotations

import contextlib
import math
import os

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

def check_flag(flag: str, value, ok: bool, *, what: str):
    """``value`` unless ``ok`` is false: then ``UserError('--flag: what, got value')``."""
    if not ok:
        raise UserError(f"{flag}: {what}, got {value!r}")
    return value


MAX_INT = 2**31 - 1  # the largest count or seed a flag or config key takes (XLA's loops and shapes are int32)


def positive_int(flag: str, value, allow_none: bool = True, *, most: int = MAX_INT):
    if value is None and allow_none:
        return None
    check_flag(flag, value, isinstance(value, int) and value >= 1, what="must be an integer >= 1")
    return check_flag(flag, value, value <= most, what=f"must be at most {most}")


def int_flag(flag: str, value, least: int = 0, *, most: int = MAX_INT):
    """``value`` when it is an integer in [least, most], else ``UserError`` naming ``flag``."""
    check_flag(flag, value, isinstance(value, int) and not isinstance(value, bool), what="must be an integer")
    check_flag(flag, value, value >= least, what=f"must be >= {least}")
    return check_flag(flag, value, value <= most, what=f"must be at most {most}")


def number_flag(flag: str, value, *, least: float | None = None, above: float | None = None,
                most: float | None = None):
    """``value`` when it is a finite number, >= ``least``, > ``above`` and <= ``most`` (those
    given), else ``UserError`` naming ``flag`` (nan and inf never pass)."""
    if value is None:
        return None
    check_flag(flag, value, isinstance(value, (int, float)) and math.isfinite(value), what="must be a finite number")
    if least is not None:
        check_flag(flag, value, value >= least, what=f"must be >= {least:g}")
    if above is not None:
        check_flag(flag, value, value > above, what=f"must be > {above:g}")
    if most is not None:
        check_flag(flag, value, value <= most, what=f"must be <= {most:g}")
    return value


def horizon_flag(flag: str, value, L: float, *, zero_means: str = "all of the task"):
    """[s] a horizon flag: 0 (``zero_means``) or a finite number of seconds of at least one control
    period ``L``; ``UserError`` naming ``flag`` otherwise."""
    number_flag(flag, value, least=0.0)
    if 0 < value < L:
        raise UserError(f"{flag}: {value:g} s is shorter than one control period (controller.L = {L * 1e3:g} ms); "
                        f"give at least {L:g} s, or 0 for {zero_means}")
    return value


# --- the output folder ---------------------------------------------------------------------


# --- atomic writes ---------------------------------------------------------------------------


# --- where a result comes from --------------------------------------------------------------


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


def check_memory(nbytes: float, what: str, hint: str, *, available: int | None = None) -> None:
    """``UserError`` when ``nbytes`` of arrays would not fit in the available memory; ``what``
    names the task and its size, ``hint`` the keys that shrink it."""
    avail = available_memory() if available is None else available
    if avail is not None and nbytes > avail:
        raise UserError(f"{what}: needs about {fmt_bytes(nbytes)} of arrays, more than the "
                        f"{fmt_bytes(avail)} of memory available; {hint}")


# --- what to print on Ctrl-C -----------------------------------------------------------------

_HINT = {"fn": None}


def set_interrupt_hint(fn) -> None:
    """``fn() -> str``: what ``experiments.commands.cli`` prints after 'interrupted' (how to resume)."""
    _HINT["fn"] = fn


def interrupt_hint() -> str:
    fn, _HINT["fn"] = _HINT["fn"], None
    if fn is None:
        return ""
    try:
        return fn() or ""
    except Exception:  # noqa: BLE001 - a hint must never mask the interrupt
        return ""


