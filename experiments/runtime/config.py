"""TOML configs: the built-in defaults, merging a user file over them, and building the objects.

Sections: [arm], [plant], [controller], [task], [tuning] (with [tuning.weights], [tuning.robust],
[tuning.heldout], [tuning.lo], [tuning.hi]), [montecarlo] (with [montecarlo.plant],
[montecarlo.params]).

The library's dataclasses are the schema (``sections``): [plant] is ``PlantOptions``,
[controller] ``RolloutConfig`` (kind, L, accel_filter_hz, feedforward), the circle keys of [task]
``CircleTask``, the optimiser keys of [tuning] ``OptConfig``, [tuning.weights] ``LossWeights``,
[tuning.robust] ``RobustConfig``, [montecarlo] ``StudyConfig``. Their keys' defaults are the fields' defaults, their values are checked by
constructing the class (``make``, which the commands use to build them), and the class's
ValueError reaches the user as a ``ConfigError`` naming section and key. ``OWN`` holds the keys
that are the config's alone (which arm, gains, tool path, bounds, horizon, held-out check).

A config error (unknown key, wrong type, non-physical value) is a ``ConfigError`` that names the
key and the reason.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import tomllib
from pathlib import Path

import numpy as np

from experiments.runtime.errors import UserError

# The keys that belong to the config alone (what to build, not how a library object behaves). A
# value's type is the type the key accepts; a list means "one number or one per joint". The other
# keys are the fields of a library dataclass (``sections``), their defaults and checks that class's.
OWN = {
    "arm": {
        "urdf": "",  # empty: the built-in arm
        "params": "",  # empty: the built-in actuator table
        "payload": 250.0,  # [kg]
    },
    "plant": {},  # hydrojax.types.PlantOptions
    "controller": {  # kind, L, accel_filter_hz: hydrojax.rollout.RolloutConfig (kind = its controller)
        "m_bar": [],  # empty: the arm's [gains] table (built-in: hydrojax/arms/hydraulic_arm.toml)
        "zeta": [],
        "omega_n": [],
        # feed-forward coefficients per joint when feedforward is 'velocity' (k_ff [mA/(rad/s)]) or
        # 'model' (scale [-]); empty: the actuator's 1/K_vel, or 1 (hydrojax.controllers.feedforward)
        "ff": [],
    },
    "task": {  # radius, speed [deg/s], revolutions, ramp [s], plane: hydrojax.task.CircleTask
        # a tool path instead of the circle (hydrojax/path.py): a CSV file (t, x, y, z [s, m],
        # optional roll, pitch, yaw [rad]; relative to the config file's folder), or line and arc
        # segments from ``start``; the circle keys are then unused (ramp and q_nominal are)
        "path": "",
        # joint references instead of a tool path (hydrojax/joint_path.py): a CSV file (t, q_1..q_n
        # [s, rad or m]; relative to the config file's folder), followed without inverse kinematics
        # (hydrojax excite writes one); the circle keys, ramp and the tool-path keys are then unused
        "joints": "",
        "segments": [],  # [{line = [x, y, z], speed = v}, {arc = [cx, cy, cz], angle = deg, speed = v}, ...]
        "start": [],  # [m] first point of the segments
        "centre": [],  # empty: the arm's [task] table
        "q_nominal": [],
    },
    "tuning": {  # the optimiser: tuning.solvers.OptConfig; experiments/commands/tune.py
        "objective": "robust",  # one of OBJECTIVES: nominal loss + risk over sampled plants + stability margin, or nominal only
        "bound_factor": 10.0,  # box [g0/f, g0·f] around the start gains, unless lo/hi are given (tuning.params.make_bounds)
        "lo": {"m_bar": [], "zeta": [], "omega_n": [], "ff": []},  # explicit lower bounds (1 or n values)
        "hi": {"m_bar": [], "zeta": [], "omega_n": [], "ff": []},  # explicit upper bounds (1 or n values)
        "horizon": "full",  # one of HORIZONS: the whole task, or vmapped shorter windows
        "windows": 8,  # number of windows (horizon = 'windows')
        "window_s": 4.0,  # [s] length of each window
        "skip_s": 0.5,  # [s] start-up transient of a window left out of the loss (also of the robust windows)
        "segment": 0,  # control periods per checkpointed segment (0: every period's carry stored: ~2x faster, less memory)
        "weights": {},  # tuning.losses.LossWeights
        "robust": {},  # objective = 'robust': tuning.robust.RobustConfig
        "heldout": {"plants": 32, "seed": 7},  # Monte Carlo check of start and tuned gains, whole task (0: none);
        # the 1024-plant study is hydrojax montecarlo --gains out/tune/gains.json
    },
    # Monte Carlo robustness study: tuning.montecarlo.StudyConfig; experiments/commands/montecarlo.py
    "montecarlo": {
        # PlantOptions flags the study switches on (over [plant]); the nominal plant has them off
        "plant": {"dead_zone": True, "hysteresis": True, "friction": True},
        # one entry per uncertain parameter, each replacing that entry of
        # tuning.plants.DEFAULT_PARAMS; dist = "none" switches one off
        "params": {},
    },
}
FILE_KEYS = (("arm.urdf", "a URDF file"), ("arm.params", "an actuator table (TOML)"), ("task.path", "a tool path (CSV)"))
OBJECTIVES = ("robust", "nominal")
HORIZONS = ("full", "windows")


def sections() -> dict:
    """The config sections that are library dataclasses: dotted section → (class, {config key:
    field}). Their keys' defaults are the class's defaults and their values are checked by
    constructing it (``make``); imported on first use, after the command has set JAX up."""
    from hydrojax.rollout import RolloutConfig
    from hydrojax.task import CircleTask
    from hydrojax.types import PlantOptions
    from tuning.losses import LossWeights
    from tuning.montecarlo import StudyConfig
    from tuning.solvers import OptConfig
    from tuning.robust import RobustConfig

    def same(cls, *leave_out):
        return {name: name for name in _field_defaults(cls) if name not in leave_out}

    return {
        "plant": (PlantOptions, same(PlantOptions)),
        "controller": (RolloutConfig, {"kind": "controller", "L": "L", "accel_filter_hz": "accel_filter_hz",
                                       "feedforward": "feedforward"}),
        "task": (CircleTask, {k: k for k in ("radius", "speed", "revolutions", "ramp", "plane")}),
        "tuning": (OptConfig, same(OptConfig, "c1", "max_trials")),
        "tuning.weights": (LossWeights, same(LossWeights)),
        "tuning.robust": (RobustConfig, same(RobustConfig)),
        "montecarlo": (StudyConfig, same(StudyConfig)),
    }


def _field_defaults(cls) -> dict:
    if dataclasses.is_dataclass(cls):
        return {f.name: f.default for f in dataclasses.fields(cls)}
    return dict(cls._field_defaults)  # a NamedTuple


def _plain(v):
    """A default as TOML holds it: tuples as lists."""
    return [_plain(x) for x in v] if isinstance(v, (tuple, list)) else v


def _table(cfg: dict, dotted: str) -> dict:
    for part in dotted.split("."):
        cfg = cfg[part]
    return cfg


def defaults() -> dict:
    """The built-in config (a fresh dict): ``OWN`` with every dataclass section's defaults."""
    d = copy.deepcopy(OWN)
    for dotted, (cls, keys) in sections().items():
        table, own = _table(d, dotted), dict(_table(d, dotted))
        fields = _field_defaults(cls)
        table.clear()
        table.update({key: _plain(fields[name]) for key, name in keys.items()})
        table.update(own)
    return d


def __getattr__(name):  # ``config.DEFAULTS``: built on first use (it imports the library)
    if name == "DEFAULTS":
        return defaults()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_LEAD = re.compile(r"(?:[A-Za-z_]\w*\.)*?([A-Za-z_]\w*)(?: \([^)]*\))?:? (.*)", re.S)


def make(cfg: dict, dotted: str, **fields):
    """The library object of section ``dotted`` of a merged config (e.g. ``make(cfg, "tuning")``
    is its ``OptConfig``), ``fields`` overriding; a ``ValueError`` of the class's checks becomes
    a ``ConfigError`` naming the section and key (``tuning.lr: must be > 0, got 0``)."""
    cls, keys = sections()[dotted]
    table = _table(cfg, dotted)
    kw = {name: table[key] for key, name in keys.items()}
    if dotted == "controller" and not kw["accel_filter_hz"]:  # 0: the built-in filter (older configs)
        del kw["accel_filter_hz"]
    kw.update(fields)
    try:
        obj = cls(**kw)
        return obj.checked() if hasattr(obj, "checked") else obj
    except (ValueError, TypeError) as err:
        msg = str(err)
        m = _LEAD.fullmatch(msg)
        by_field = {name: key for key, name in keys.items()}
        if m and m.group(1) in by_field:
            raise ConfigError(f"{dotted}.{by_field[m.group(1)]}: {m.group(2)}") from None
        raise ConfigError(f"{dotted}: {msg}") from None


class ConfigError(UserError):
    """A config value that hydrojax will not run with; the message names the key (and the file or
    the command-line flag it came from)."""


def _check_numbers(key, value, default):
    """A list-typed key: one number or a list of numbers (a list of such lists where the default
    is one, e.g. task.plane), every one finite."""
    if key.endswith("task.segments"):  # a list of tables: checked by hydrojax.path (errors name the segment)
        if not isinstance(value, list) or not all(isinstance(x, dict) for x in value):
            raise ConfigError(f"{key}: expected a list of tables like {{line = [x, y, z], speed = v}}, got {value!r}")
        return
    nested = bool(default) and isinstance(default[0], list)
    items = value if isinstance(value, list) else [value]
    if nested and not isinstance(value, list):
        raise ConfigError(f"{key}: expected a list of lists of numbers, got {value!r}")
    for i, item in enumerate(items):
        if nested:
            if not isinstance(item, list):
                raise ConfigError(f"{key}[{i}]: expected a list of numbers, got {item!r}")
            _check_numbers(f"{key}[{i}]", item, [0.0])
            continue
        if isinstance(item, bool) or not isinstance(item, (int, float)):
            raise ConfigError(f"{key}[{i}]: expected a number, got {type(item).__name__} ({item!r})")
        if not math.isfinite(item):
            raise ConfigError(f"{key}[{i}]: must be finite, got {item}")


MAX_INT = 2**31 - 1  # the largest integer an integer key takes (counts, seeds, substeps: XLA's int32)
MAX_EXACT = 2**53  # an integer beyond this is no number a float key means (a float64 loses its digits)


def _check_sizes(key: str, value) -> None:
    """Every integer of a user's table (any depth) small enough for a float64: a 400-digit integer
    is a slip, refused naming the key (not an overflow later)."""
    if isinstance(value, dict):
        for k, v in value.items():
            _check_sizes(f"{key}.{k}" if key else str(k), v)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_sizes(f"{key}[{i}]", v)
    elif isinstance(value, int) and not isinstance(value, bool) and abs(value) > MAX_EXACT:
        digits = len(str(abs(value)))
        raise ConfigError(f"{key}: {value if digits <= 24 else f'a {digits}-digit integer'} is too large "
                          f"(integers up to {MAX_INT} for a count, 2^53 for a number)")


def _check_type(key, value, default):
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, list):
        ok = isinstance(value, (list, int, float)) and not isinstance(value, bool)
    elif isinstance(default, dict):
        ok = isinstance(value, dict)
    else:  # pragma: no cover
        ok = True
    if not ok:
        raise ConfigError(f"{key}: expected {type(default).__name__}, got {type(value).__name__} ({value!r})")
    if isinstance(default, list):
        _check_numbers(key, value, default)
    if isinstance(value, float) and not np.isfinite(value):
        raise ConfigError(f"{key}: must be finite, got {value}")
    if isinstance(default, int) and not isinstance(default, bool) and abs(value) > MAX_INT:
        raise ConfigError(f"{key}: {value} is too large (at most {MAX_INT})")


def merge(base: dict, user: dict, prefix: str = "", *, schema: dict | None = None) -> dict:
    """``user`` over ``base``, refusing keys the schema does not know (sections [tuning] and
    [montecarlo] are checked by their own modules against their own defaults)."""
    schema = base if schema is None else schema
    out = copy.deepcopy(base)
    for key, value in user.items():
        name = f"{prefix}{key}"
        if key not in schema:
            known = ", ".join(sorted(schema)) or "(none)"
            raise ConfigError(f"{name}: unknown key (known: {known})")
        default = schema[key]
        _check_type(name, value, default)
        if isinstance(default, dict) and default:
            out[key] = merge(out[key], value, f"{name}.", schema=default)
        else:
            out[key] = copy.deepcopy(value)
    return out


def load(path=None, overrides: dict | None = None, flags: dict | None = None) -> dict:
    """The merged config: defaults, then the TOML file at ``path`` (if any), then ``overrides``.

    flags: {dotted key: command-line flag} of the overrides that came from flags (e.g.
    ``{"montecarlo.n": "--n"}``): an error on such a key names the flag, ``--n (montecarlo.n): ...``;
    an error on another key names the file. Errors are ``ConfigError``."""
    cfg = defaults()
    flags = {k: f for k, f in (flags or {}).items() if _has(overrides or {}, k)}
    try:
        if path is not None:
            path = Path(path)
            if path.is_dir():
                raise ConfigError(f"config file {path}: is a folder, expected a TOML file")
            if not path.is_file():
                raise ConfigError(f"config file not found: {path}")
            try:
                raw = path.read_bytes()
                if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
                    raise ConfigError(f"{path}: not valid TOML (UTF-16 text, byte-order mark {raw[:2].hex(' ')}); save "
                                      "the config as UTF-8")
                user = tomllib.loads(raw.decode("utf-8-sig"))  # a byte-order mark, as some editors write, dropped
            except tomllib.TOMLDecodeError as err:
                raise ConfigError(f"{path}: not valid TOML ({err})") from None
            except UnicodeDecodeError as err:
                raise ConfigError(f"{path}: not valid TOML (not UTF-8 text: {err.reason} at byte {err.start})") from None
            except OSError as err:
                raise ConfigError(f"{path}: cannot read ({err.strerror or err})") from None
            try:
                _check_sizes("", user)
                cfg = merge(cfg, user)
            except ConfigError as err:
                raise ConfigError(f"{path}: {err}") from None
            for key in ("path", "joints"):
                tp = cfg["task"][key]
                if tp and not Path(tp).is_absolute():  # a tool path relative to the config file
                    cfg["task"][key] = str((path.parent / tp).resolve())  # absolute: a shown config works anywhere
        if overrides:
            _check_sizes("", overrides)
            cfg = merge(cfg, overrides)
        _validate(cfg)
    except ConfigError as err:
        raise ConfigError(_attribute(str(err), flags, path)) from None
    return cfg


def _has(d: dict, dotted: str) -> bool:
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return False
        d = d[part]
    return True


def _attribute(msg: str, flags: dict, path) -> str:
    """Name the flag (or the file) a config error came from."""
    if path is not None and (msg.startswith(f"{path}:") or msg.startswith("config file")):
        return msg
    for key, flag in flags.items():
        if msg.startswith(f"{key}:") or msg.startswith(f"{key} ") or msg.startswith(f"{key}["):
            return f"{flag} ({key}){msg[len(key):]}"
    return f"{path}: {msg}" if path is not None else msg


def _validate(cfg):
    """Every dataclass section by its class (``make``), then the config's own keys."""
    for dotted in sections():
        make(cfg, dotted)
    from hydrojax.io.urdf import check_payload_mass  # one check, one message, for the API and the config

    try:
        check_payload_mass(cfg["arm"]["payload"], "arm.payload")
    except ValueError as err:
        raise ConfigError(str(err)) from None
    for key in ("m_bar", "zeta", "omega_n", "ff"):
        vals = np.atleast_1d(np.asarray(cfg["controller"][key], dtype=float))
        if vals.size and not (np.all(np.isfinite(vals)) and np.all(vals > 0)):
            raise ConfigError(f"controller.{key}: every value must be finite and > 0, got {cfg['controller'][key]}")
    for key, what in FILE_KEYS:
        section, name = key.split(".")
        f = cfg[section][name]
        if f and Path(f).is_dir():
            raise ConfigError(f"{key}: {f} is a folder, expected {what}")
    t = cfg["task"]
    if t["path"] and t["segments"]:
        raise ConfigError("task.path and task.segments: give one of them, not both")
    if t["joints"] and (t["path"] or t["segments"]):
        raise ConfigError("task.joints: give joint references or a tool path (task.path, task.segments), not both")
    if t["segments"] and len(t["start"]) != 3:
        raise ConfigError(f"task.start: expected the 3 coordinates [m] of the segments' first point, got {t['start']!r}")
    if t["start"] and not t["segments"]:
        raise ConfigError("task.start: only used with task.segments")
    c = t["centre"]
    if c != [] and (not isinstance(c, list) or len(c) != 3):
        raise ConfigError(f"task.centre: expected 3 numbers [m], got {c!r}")
    _validate_montecarlo(cfg["montecarlo"])
    h, L = cfg["montecarlo"]["horizon"], cfg["controller"]["L"]
    if 0 < h < L:
        raise ConfigError(f"montecarlo.horizon: {h:g} s is shorter than one control period (controller.L = "
                          f"{L * 1e3:g} ms); give at least {L:g} s, or 0 for the whole task")
    _validate_tuning(cfg["tuning"])
    _validate_together(cfg)


MIN_PLANT_STEP = 1e-6  # [s] a plant step below 1 µs (controller.L / substeps) resolves nothing: the
# fastest mode of the actuators (hydrojax.types.Hydraulics: the oil column, ~100 Hz; the spool, tau_v
# ~ 1 ms) is thousands of such steps; the run would take hours
MAX_PLANT_STEPS = 10**9  # plant steps of one rollout of the task (periods × substeps): an hour or more on a CPU


def _validate_together(cfg):
    """Options that are each valid but not together, with the defaults they combine with: the
    plant's substeps against the control period and the task's length, the dither against the
    substeps' Nyquist frequency, [montecarlo.plant]'s flags over [plant] (the sampled plants of
    ``montecarlo`` and of ``tune``'s robust objective), the training windows against their skip
    and the control period."""
    p, L = cfg["plant"], cfg["controller"]["L"]
    step = L / p["substeps"]
    if p["substeps"] > 1 and step < MIN_PLANT_STEP * (1 - 1e-9):  # (a tiny L alone: the task's memory check)
        raise ConfigError(f"plant.substeps: {p['substeps']} substeps of controller.L = {L * 1e3:g} ms is a plant step "
                          f"of {step:.3g} s, below {MIN_PLANT_STEP * 1e6:g} µs (it resolves nothing and would run for "
                          f"hours); give at most {max(1, math.floor(L / MIN_PLANT_STEP * (1 + 1e-9)))}")
    nyquist = 0.5 * p["substeps"] / L
    if p["dither_mA"] > 0 and not p["dither_hz"] < nyquist:
        raise ConfigError(f"plant.dither_hz: {p['dither_hz']:g} Hz is not below the substeps' Nyquist frequency "
                          f"substeps/(2 controller.L) = {nyquist:g} Hz (plant.substeps = {p['substeps']}); raise "
                          f"plant.substeps to at least {math.floor(2 * p['dither_hz'] * L) + 1} or lower the dither")
    study = {**p, **cfg["montecarlo"]["plant"]}
    if study["friction"] and study["friction_model"] == "stick" and study["integrator"] == "rk4":
        raise ConfigError(f"plant.integrator: 'rk4' does not run with sticking friction (friction_model 'stick', an "
                          f"impulse of the semi-implicit Euler step), which the sampled plants of montecarlo and of "
                          f"tune's robust objective switch on (montecarlo.plant.friction, true by default); use integrator 'semi_implicit_euler', "
                          f"plant.friction_model = 'smooth', or montecarlo.plant.friction = false")
    t = cfg["tuning"]
    windows = []
    if t["horizon"] == "windows":
        windows.append(("tuning.window_s", t["window_s"]))
    if t["objective"] == "robust":
        windows.append(("tuning.robust.window_s", t["robust"]["window_s"]))
    for key, w in windows:
        if not w - t["skip_s"] >= L:
            raise ConfigError(f"{key}: a window of {w:g} s leaves less than one control period ({L * 1e3:g} ms) after "
                              f"its skipped start-up (tuning.skip_s = {t['skip_s']:g} s): nothing to train on; "
                              f"lengthen the window or shorten tuning.skip_s")


def _validate_montecarlo(mc):
    for flag, v in mc["plant"].items():
        if not isinstance(v, bool):
            raise ConfigError(f"montecarlo.plant.{flag}: expected true or false, got {v!r}")
    from tuning.plants import parse_spec  # the distributions' own checks (ValueError naming the key)

    try:
        parse_spec(mc["params"])
    except ValueError as err:
        raise ConfigError(str(err)) from None


def _validate_tuning(t):
    def choice(key, x, options):
        if x not in options:
            raise ConfigError(f"tuning.{key}: must be one of {', '.join(map(repr, options))}, got {x!r}")

    for key in ("windows", "window_s"):
        if not t[key] > 0:
            raise ConfigError(f"tuning.{key}: must be > 0, got {t[key]}")
    for key in ("skip_s", "segment"):
        if t[key] < 0:
            raise ConfigError(f"tuning.{key}: must be >= 0, got {t[key]}")
    if not t["skip_s"] < t["window_s"]:
        raise ConfigError(f"tuning.skip_s: must be < tuning.window_s ({t['window_s']} s), got {t['skip_s']}")
    if not t["bound_factor"] > 1:
        raise ConfigError(f"tuning.bound_factor: must be > 1, got {t['bound_factor']}")
    choice("horizon", t["horizon"], HORIZONS)
    choice("objective", t["objective"], OBJECTIVES)
    h = t["heldout"]
    if h["plants"] < 0 or h["seed"] < 0:
        raise ConfigError(f"tuning.heldout: plants and seed must be >= 0, got {h}")
    from tuning.params import check_bound_tables

    try:
        check_bound_tables(t["lo"], t["hi"])
    except ValueError as err:  # its messages name 'lo.<gain>' / 'hi.<gain>', keys of [tuning]
        raise ConfigError(re.sub(r"\b(lo|hi)\.", r"tuning.\1.", str(err))) from None


def check_replay(cfg: dict) -> None:
    """``ConfigError`` for the [plant] options ``identify`` cannot honour: it replays each logged
    current held over its period (``opts.substeps`` plant steps, as a run does), but a log does not
    record the valve driver's dither, so a dither would be left out of the replay."""
    p = cfg["plant"]
    if p["dither_mA"] > 0:
        raise ConfigError(f"plant.dither_mA: {p['dither_mA']:g} mA of dither is not replayed by identify (a log records "
                          "the controller's current, not the driver's dither inside the period); set plant.dither_mA "
                          "= 0 to identify, and identify from logs of runs without dither")


# --- the effective config as TOML (``hydrojax config show``) --------------------------------------


