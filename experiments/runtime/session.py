"""What every command and study does before and around its work: the XLA flags, the persistent
compilation cache, float64, the config loaded (``started``), and the one error path
(``run_main``: user errors, interrupts, exit codes).

Compiled programs are kept between runs in a persistent XLA compilation cache (JAX's own), so the
second ``hydrojax tune`` or ``simulate`` of the same arm, task and horizon skips compilation:
``$HYDROJAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/hydrojax/xla`` or ``~/.cache/hydrojax/xla``;
``HYDROJAX_CACHE_DIR=`` (empty) switches it off. ``hydrojax bench`` never uses it (it measures
compile time). The folder grows by a few MB per distinct program (delete it at will); JAX's size
cap would need the ``filelock`` package, not worth a dependency here.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
from pathlib import Path
from typing import NamedTuple


YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="  # XLA:CPU's batched reductions off its YNN library (float32 ran slower there)
NO_CACHE = {"bench", "bench_grad"}  # commands and studies that measure compilation


def available_cores() -> int:
    """CPU cores this process may run on (the affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


# flags an older jaxlib does not know (an unknown flag in XLA_FLAGS aborts XLA): {flag: first
# jaxlib (major, minor) known to have it}; 0.6.2 lacks the YNN flag, 0.10.2 has it
NEWER_FLAGS = {"--xla_cpu_experimental_ynn_fusion_type": (0, 7)}


def jaxlib_version() -> tuple:
    """(major, minor) of the installed jaxlib, read without importing JAX; (0, 0) if unknown."""
    from importlib import metadata

    try:
        return tuple(int(x) for x in metadata.version("jaxlib").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return (0, 0)


def known_flag(flag: str) -> bool:
    """Whether the installed jaxlib knows XLA flag ``flag`` (as far as ``NEWER_FLAGS`` says)."""
    first = NEWER_FLAGS.get(flag.split("=")[0])
    return first is None or jaxlib_version() >= first


def set_xla_flags(host_devices: int | None = None, extra: tuple = ()) -> str:
    """XLA_FLAGS for this process, set before JAX is imported (JAX reads them once): ``extra``
    flags and ``--xla_force_host_platform_device_count`` (``host_devices``; None: one XLA host
    device per available core, because one XLA CPU device runs a batch of plants on one core).
    A user's own XLA_FLAGS are kept as they are (only the device count is added when they have
    none). Returns a note for the log."""
    host_devices = available_cores() if host_devices is None else host_devices
    if "jax" in sys.modules:
        return "jax already imported: XLA_FLAGS left as they are"
    user = os.environ.get("XLA_FLAGS")
    extra = [f for f in extra if known_flag(f)]  # e.g. the YNN flag on a jaxlib without it
    flags = list(extra) if user is None else user.split()
    if host_devices > 1 and not any(f.startswith("--xla_force_host_platform_device_count") for f in flags):
        flags.append(f"--xla_force_host_platform_device_count={host_devices}")
    os.environ["XLA_FLAGS"] = " ".join(flags)
    return f"XLA_FLAGS={os.environ['XLA_FLAGS']!r}" + (" (user's)" if user is not None else "")


def compile_cache_dir() -> str | None:
    """Folder of the persistent compilation cache, or None when switched off."""
    if "HYDROJAX_CACHE_DIR" in os.environ:
        return os.environ["HYDROJAX_CACHE_DIR"] or None
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return str(Path(base) / "hydrojax" / "xla")


def use_compile_cache(command: str) -> str | None:
    """Point JAX's persistent compilation cache at ``compile_cache_dir()`` for ``command``.

    Through environment variables, which JAX reads when it is imported: the commands import JAX
    themselves (``montecarlo`` must set XLA_FLAGS first), and a process that has imported JAX
    already keeps its settings. Programs compiling in under 0.5 s are not stored."""
    path = compile_cache_dir()
    if command in NO_CACHE or path is None or "jax" in sys.modules:
        return None
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", path)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    return os.environ["JAX_COMPILATION_CACHE_DIR"]


@contextlib.contextmanager
def _argparse_errors_as_user_errors():
    """argparse's errors (an unknown flag, a value of the wrong type) as ``UserError`` while a
    command parses its arguments: one line, exit 2, like every other bad input (``--help`` is
    untouched)."""
    from experiments.runtime.errors import UserError

    def error(self, message):
        raise UserError(" ".join(message.split()))

    saved = argparse.ArgumentParser.error
    argparse.ArgumentParser.error = error
    try:
        yield
    finally:
        argparse.ArgumentParser.error = saved


@contextlib.contextmanager
def started(command: str, args, *, float64=True, overrides: dict | None = None, flags: dict | None = None,
            lock: bool = True, out_files: dict | None = None, config: bool = True):
    """The prologue every command and study shares once its arguments are parsed, before any work:

    1. the config: ``args.config`` (when the command has one) merged over the defaults with
       ``overrides`` (``flags``: the flag each overridden key stands for, so that an error names
       it), checked (``config=False``: none loaded, ``cfg`` is None);
    2. JAX's precision: float64 unless ``float64`` is false (a callable: of the config);
    3. the output files named by ``out_files`` ({flag: path or None}, e.g. ``{"--log": args.log}``)
       checked (their folder a writable folder, not under a file);
    4. the output folder ``args.out`` checked and locked for the run (``files.locked_out``;
       ``lock=False``: a process that writes nothing, e.g. a distributed worker).

    command: the name of a ``hydrojax`` command or a study's program. Yields (cfg, out). A bad
    input raises ``UserError``, which ``run_main`` prints as one line."""
    import jax

    from experiments.runtime import config as config_mod
    from experiments.runtime import files

    if not callable(float64):
        jax.config.update("jax_enable_x64", bool(float64))
    cfg = config_mod.load(getattr(args, "config", None), overrides, flags=flags) if config else None
    if callable(float64):
        jax.config.update("jax_enable_x64", bool(float64(cfg)))
    for flag, path in (out_files or {}).items():
        if path is not None:
            files.prepare_out_file(path, flag)
    if not lock:
        yield cfg, Path(args.out)
        return
    with files.locked_out(args.out, command) as out:
        yield cfg, out


class Prepared(NamedTuple):
    """What ``prepare`` hands a command: the merged config, the locked output folder, the run
    (``experiments.runtime.build.Run``, cut to ``--horizon``; None without a build) and the gain
    set (``--gains``, or what the command's ``inputs`` read, else the run's own)."""

    cfg: dict
    out: Path
    run: object
    gains: object


@contextlib.contextmanager
def prepare(command: str, args, *, cut: bool = True, inputs=None, build_run: bool = True, **started_kw):
    """``started`` (``started_kw`` passed on), then what the commands that run the task share: the
    ``--horizon`` checked against the control period, the ``--gains`` file read and checked against
    the arm before the inverse kinematics of the task (the first computation), the run built
    (``build.build``) and cut to the horizon (``cut``; else left whole, for a caller that cuts
    what it simulates itself). Yields a ``Prepared``; a bad input raises ``UserError``.

    inputs: a command's own inputs in place of the ``--gains`` file, ``inputs(cfg, out, model) ->
    (cfg, gains)`` with the arm ``model`` made, before the build: its checks, a config it changes
    (the task cut to a horizon) and the gain set(s) it read (None: the run's own), e.g. tune's
    checkpoint check, montecarlo's several gain files. build_run: False yields no run
    (``Prepared.run`` None: tune --front builds one per point)."""
    from experiments.runtime import build, errors, gains_io

    with started(command, args, **started_kw) as (cfg, out):
        horizon = (getattr(args, "horizon", None) or 0.0) if cfg is not None else 0.0
        if horizon:
            errors.horizon_flag("--horizon", horizon, cfg["controller"]["L"])
        model, gains = None, None
        if inputs is not None:
            with errors.user_errors():
                model = build.make_model(cfg)
            cfg, gains = inputs(cfg, out, model)
        elif cfg is not None and getattr(args, "gains", None):
            with errors.user_errors("--gains"):
                model = build.make_model(cfg)
                gains = gains_io.load_gains(args.gains, model.n, cfg["controller"]["L"],
                                            feedforward=cfg["controller"]["feedforward"], joint_names=model.body.joint_names)
        if not build_run:
            yield Prepared(cfg, out, None, gains)
            return
        with errors.user_errors():
            run = build.build(cfg, model=model)
        if horizon and cut:
            run = run._replace(ref=build.truncate(run.ref, horizon, run.rcfg.L))
        yield Prepared(cfg, out, run, run.gains if gains is None else gains)


def run_main(prog: str, main, argv: list[str]) -> int:
    """``main(argv)`` under the one error path of every command and study (``prog``: how it is
    typed, e.g. ``hydrojax tune``).

    A ``UserError`` (bad file, key, value, flag or checkpoint) is one line ``<prog>: <reason>`` on
    stderr and exit 2; Ctrl-C (SIGINT) or SIGTERM, at any moment, is one line saying what was kept
    and how to resume, exit 130 (143 for SIGTERM), also when the signal came where the command
    could not stop (``tuning.interrupt.handled``); any other exception is a bug and keeps its
    traceback."""
    from experiments.runtime import errors, provenance
    from tuning import interrupt

    provenance.set_command_line(" ".join([prog, *argv]))
    try:
        with interrupt.handled():
            try:
                with _argparse_errors_as_user_errors():
                    code = int(main(argv) or 0)
            except errors.UserError as err:
                print(f"{prog}: {err}", file=sys.stderr, flush=True)
                return errors.EXIT_USAGE
            except errors.Interrupted as err:
                return _interrupted(prog, f"; {err}", newline=False)
            except BrokenPipeError:  # the reader went away (``hydrojax config show | head``): not an error
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
                return 0
            except KeyboardInterrupt:
                hint = errors.interrupt_hint()
                return _interrupted(prog, f"; {hint}" if hint else "")
            except Exception as err:  # an interrupt that a library turned into its own error (an import)
                if interrupt.received() is None or not _caused_by_interrupt(err):
                    raise
                return _interrupted(prog)
            if interrupt.received() is not None:  # it came where the command could not stop
                return _interrupted(prog, " (the signal came where the command could not stop; it went on to its "
                                    "end, and what it wrote is whole)", newline=False)
            return code
    finally:
        errors.set_interrupt_hint(None)
        provenance.set_command_line(None)


def _caused_by_interrupt(err: BaseException) -> bool:
    """Whether ``err`` was raised while a ``KeyboardInterrupt`` unwound (numpy's and jaxlib's
    extensions turn one during their import into an ImportError)."""
    seen = set()
    while err is not None and id(err) not in seen:
        if isinstance(err, KeyboardInterrupt):
            return True
        seen.add(id(err))
        err = err.__cause__ or err.__context__
    return False


def _interrupted(prog: str, detail: str = "", newline: bool = True) -> int:
    """Print ``<prog>: interrupted<detail>`` (``terminated (SIGTERM)`` for SIGTERM; ``newline``:
    on a line of its own after the terminal's ^C) and return 130, or 143 for SIGTERM (128 + the
    signal number, as a shell reports it)."""
    import signal

    from experiments.runtime import errors
    from tuning import interrupt

    term = interrupt.received() == signal.SIGTERM
    lead = "\n" if newline and not term else ""
    print(f"{lead}{prog}: {'terminated (SIGTERM)' if term else 'interrupted'}{detail}", file=sys.stderr, flush=True)
    return errors.EXIT_TERMINATED if term else errors.EXIT_INTERRUPTED


def program_exit(code: int) -> int:
    """A program's exit: after an interrupt, straight out (``os._exit``) once the streams are
    flushed, so that no library's teardown runs on a half-stopped state (XLA's threads have been
    seen to crash there); every file the command writes is whole and closed by then."""
    from experiments.runtime import errors

    if code in (errors.EXIT_INTERRUPTED, errors.EXIT_TERMINATED):
        for f in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                f.flush()
        os._exit(code)
    return code


def study_prog(name: str) -> str:
    return f"python -m experiments.studies.{name}"


def run_study(name: str, argv: list[str] | None = None) -> int:
    """Run the study ``experiments/studies/<name>.py`` under the one error path (``run_main``),
    as ``python -m experiments.studies.<name>`` does (``argv`` None: as that program, which exits at
    once after an interrupt, ``program_exit``)."""
    program = argv is None
    argv = list(sys.argv[1:] if argv is None else argv)
    use_compile_cache(name)  # the commands' persistent cache (the studies compile the same programs)
    code = run_main(study_prog(name), lambda a: importlib.import_module(f"experiments.studies.{name}").main(a), argv)
    return program_exit(code) if program else code
