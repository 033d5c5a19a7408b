"""The built-in arm (``arms/hydraulic_arm.urdf`` + ``arms/hydraulic_arm.toml``) and the host-side
construction of a full ``Model`` from a rigid body and a table of actuator parameters.

How every number of the built-in arm was chosen: ``arms/ARM.md``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.types import Hydraulics, Model, Nonlinearities, RigidBody
from hydrojax.io.urdf import URDFError, check_payload_mass, check_payload_p, load_urdf

ARMS = Path(__file__).parent / "arms"
DEFAULT_URDF = ARMS / "hydraulic_arm.urdf"
DEFAULT_PARAMS = ARMS / "hydraulic_arm.toml"

# name → (section, check, what the check means); check(x) is applied elementwise
_POS = (lambda x: x > 0, "> 0")
_NONNEG = (lambda x: x >= 0, ">= 0")
_EFF = (lambda x: (x > 0) & (x <= 1), "in (0, 1]")
HYDRAULIC_KEYS = {
    "P_s": ("supply", *_POS), "rho": ("supply", *_POS),
    "Cd_w": ("actuators", *_POS), "K_v": ("actuators", *_POS), "u_max": ("actuators", *_POS),
    "tau_v": ("actuators", *_POS), "D": ("actuators", *_POS), "N": ("actuators", *_POS),
    "eta": ("actuators", *_EFF), "J_m": ("actuators", *_NONNEG), "V_t": ("actuators", *_POS),
    "beta_e": ("actuators", *_POS), "C_tm": ("actuators", *_NONNEG), "K_c": ("actuators", *_NONNEG),
    "B_m": ("actuators", *_NONNEG), "P_relief": ("actuators", *_POS), "K_relief": ("actuators", *_POS),
}
NONLINEARITY_KEYS = {
    "dead_zone": _NONNEG, "hysteresis": _NONNEG, "threshold": _NONNEG, "smooth_u": _POS, "F_c": _NONNEG, "F_s": _NONNEG,
    "v_s": _POS, "v_eps": _POS, "encoder_noise": _NONNEG, "encoder_res": _NONNEG,
}


# Values no real arm has, that a unit slip gives: key → (least, most) in SI units (None: no bound),
# what the quantity is, and the unit the value then looks like it is in.
UNIT_SLIPS = {
    "P_s": (1e5, None, "a supply pressure [Pa] below 1 bar", "bar (210 bar = 2.1e7 Pa)"),
    "P_relief": (1e5, None, "a relief pressure [Pa] below 1 bar", "bar (231 bar = 2.31e7 Pa)"),
    "beta_e": (1e6, None, "a bulk modulus [Pa] below 10 bar (oil: about 1.6e9 Pa)", "bar or MPa (1 MPa = 1e6 Pa)"),
    "K_v": (None, 1e-2, "a spool stroke per current [m/mA] over 1 cm per mA", "mm/mA (0.04 mm/mA = 4e-5 m/mA)"),
}


# The valve's widths [mA] against its rated current u_max, from the class of the built-in arm's valves
# (Moog G761/D761 class servo valves, ARM.md "Valve": hysteresis < 3 % and threshold < 0.5 % of rated
# current, a null dead band of a fraction of a per cent): far outside it, by a factor of ten or more,
# a value is no such valve (a slip of unit or of key), refused. Key → (most, what the class has).
VALVE_WIDTHS = (
    ("dead_zone", 0.25, "a servo or proportional valve's null dead band (half-width) is a few per cent at most"),
    ("hysteresis", 0.30, "a servo valve's hysteresis (full loop width) is under 3 % of it"),
)


def _unit_slip(section: str, key: str, arr) -> None:
    """ValueError when ``arr`` is outside the range of ``UNIT_SLIPS[key]``, naming the likely unit."""
    if key not in UNIT_SLIPS:
        return
    least, most, what, unit = UNIT_SLIPS[key]
    a = np.atleast_1d(np.asarray(arr, dtype=float))
    bad = np.flatnonzero((a < least) if least is not None else (a > most))
    if bad.size:
        j = int(bad[0])
        at = f" (joint {j + 1})" if a.size > 1 else ""
        raise ValueError(f"[{section}] {key}: {a[j]:g}{at} is {what}: it looks like a value in {unit}; "
                         f"give it in SI units")


def load_params(path=DEFAULT_PARAMS) -> dict:
    """Read an actuator-parameter TOML (schema of ``arms/hydraulic_arm.toml``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"actuator parameter file not found: {path}")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML ({err})") from None
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not valid TOML (not UTF-8 text: {err.reason} at byte {err.start})") from None


def _array(section, key, value, n, check, what):
    where = f"[{section}] {key}"
    if hasattr(value, "dtype"):  # an array given through the Python API
        if np.asarray(value).dtype.kind not in "iuf":
            raise ValueError(f"{where}: expected numbers, got an array of {np.asarray(value).dtype}")
    else:
        for i, x in enumerate(value if isinstance(value, (list, tuple)) else [value]):
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise ValueError(f"{where}: expected a number or one number per joint, got {value!r} (item {i + 1})")
    arr = np.asarray(value, dtype=float)
    if n is not None and arr.ndim == 0:
        arr = np.full(n, float(arr))
    if n is not None and arr.shape != (n,):
        raise ValueError(f"{where}: expected {n} values (one per joint), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: values must be finite, got {value}")
    if not np.all(check(arr)):
        raise ValueError(f"{where}: values must be {what}, got {value}")
    return jnp.asarray(arr)


def build_model(body: RigidBody, params: dict) -> Model:
    """A full ``Model`` from a rigid body and the parsed parameter tables (validated, with errors
    naming the key). Sections: [supply], [actuators], [nonlinearities]; see the built-in TOML."""
    n = body.n
    hyd = {}
    for key, (section, check, what) in HYDRAULIC_KEYS.items():
        table = params.get(section, {})
        if key not in table:
            raise ValueError(f"[{section}] {key}: missing")
        hyd[key] = _array(section, key, table[key], None if section == "supply" else n, check, what)
        _unit_slip(section, key, hyd[key])
    for section, keys in (("supply", ("P_s", "rho")), ("actuators", tuple(k for k, v in HYDRAULIC_KEYS.items() if v[0] == "actuators")), ("nonlinearities", tuple(NONLINEARITY_KEYS))):
        unknown = set(params.get(section, {})) - set(keys)
        if unknown:
            raise ValueError(f"[{section}]: unknown keys {sorted(unknown)}")
    nl_table = params.get("nonlinearities", {})
    nl = {}
    for key, (check, what) in NONLINEARITY_KEYS.items():
        if key not in nl_table:
            raise ValueError(f"[nonlinearities] {key}: missing")
        nl[key] = _array("nonlinearities", key, nl_table[key], n, check, what)
    if np.any(np.asarray(nl["threshold"]) > np.asarray(nl["hysteresis"])):
        raise ValueError("[nonlinearities] threshold: the valve's threshold must be <= its hysteresis (both [mA]: "
                         "the current change that reverses the output, and the full loop width)")
    u_max = np.broadcast_to(np.asarray(hyd["u_max"], float), (n,))
    for key, most, what in VALVE_WIDTHS:
        over = np.flatnonzero(np.asarray(nl[key]) > most * u_max)
        if over.size:
            j = int(over[0])
            raise ValueError(f"[nonlinearities] {key}: {float(nl[key][j]):g} mA (joint {j + 1}) is "
                             f"{float(nl[key][j]) / u_max[j]:.3g} times the valve's rated current ({u_max[j]:g} mA, "
                             f"[actuators] u_max); {what}: at most {most:.0%} of it ({most * u_max[j]:g} mA)")
    if np.any(np.asarray(nl["F_s"]) < np.asarray(nl["F_c"])):
        raise ValueError("[nonlinearities] F_s: static friction must be >= Coulomb friction F_c")
    hyd = Hydraulics(**hyd)
    nl["J_min"] = joint_inertia_bound(body, hyd)
    return Model(body=body, hyd=hyd, nl=Nonlinearities(**nl))


def joint_inertia_bound(body: RigidBody, hyd: Hydraulics, samples: int = 256, *, seed: int = 0):
    """(n,) [kg m² or kg] a lower bound of each joint's inertia M_ii(q) (armature N² J_m included)
    over the workspace without payload: 0.8 × the minimum over q = 0 and ``samples`` uniform
    draws within the joint limits (limits beyond ±π clipped to ±π). The implicit friction step
    uses it (``integrators``); a payload only adds inertia, so it stays a bound."""
    lo = np.clip(np.asarray(body.q_min, float), -np.pi, np.pi)
    hi = np.clip(np.asarray(body.q_max, float), -np.pi, np.pi)
    rng = np.random.default_rng(seed)
    qs = np.concatenate([np.zeros((1, body.n)), rng.uniform(lo, hi, (samples, body.n))])
    empty = body.replace(payload_mass=jnp.zeros_like(body.payload_mass))
    m = Model(body=empty, hyd=hyd, nl=None)
    diag = _diag_M(m, jnp.asarray(qs, dtype=jnp.asarray(body.mass).dtype))
    return jnp.asarray(0.8 * np.min(np.asarray(diag), axis=0))


def _diag_M(model, qs):
    from hydrojax.dynamics import mass_matrix

    return jax.vmap(lambda q: jnp.diag(mass_matrix(model, q)))(qs)


_diag_M = jax.jit(_diag_M)


def default_arm(payload_mass: float | None = None, params: dict | None = None) -> Model:
    """The built-in 6-DOF R-P-R-R-R-R hydraulic arm as a full ``Model``.

    payload_mass: [kg] point mass at the tool (default: the TOML's, 250 kg), 0..∞.
    params: parsed parameter tables to use instead of the built-in TOML.
    Arrays take the default JAX float dtype at call time (float64 if x64 is enabled).
    """
    params = load_params() if params is None else params
    mass, p = payload_of(params)
    if payload_mass is not None:
        mass = check_payload_mass(payload_mass)
    body = load_urdf(DEFAULT_URDF, tool_link="tool", payload_mass=mass, payload_p=p)
    return build_model(body, params)


def payload_of(params: dict) -> tuple[float, np.ndarray]:
    """(mass [kg], position (3,) [m] in the tool frame) of a parameter table's [payload] section,
    checked (``URDFError`` naming ``[payload] mass`` / ``[payload] p``); absent: 0 kg at the origin."""
    pay = params.get("payload", {})
    if not isinstance(pay, dict):
        raise URDFError(f"[payload]: expected a table with mass and p, got {pay!r}")
    unknown = set(pay) - {"mass", "p"}
    if unknown:
        raise URDFError(f"[payload]: unknown keys {sorted(unknown)}")
    return (check_payload_mass(pay.get("mass", 0.0), "[payload] mass"),
            check_payload_p(pay.get("p", (0.0, 0.0, 0.0)), "[payload] p"))


def default_task() -> dict:
    """The built-in arm's [task] table: circle centre (3,) [m], radius [m], q_nominal (n,)."""
    return dict(load_params().get("task", {}))


def gains_table(params: dict | None = None) -> dict:
    """The [gains] table of an actuator TOML (built-in: found by the Chang & Jung procedure,
    ``python -m experiments.studies.default_gains``): {m_bar, zeta, omega_n: list} for the keys present,
    each 1 or n values; {} when the table has none."""
    from hydrojax.controllers import Gains

    table = (load_params() if params is None else params).get("gains", {})
    return {k: list(np.atleast_1d(table[k])) for k in Gains._fields if k in table}


def default_gains(n: int = 6, params: dict | None = None):
    """The arm's default TDC ``Gains`` ((n,) each) from its [gains] table (``gains_table``; one
    value: the same on every joint). ValueError when a gain is missing or has neither 1 nor n
    values."""
    from hydrojax.controllers import FEEDBACK, Gains

    table = gains_table(params)
    vals = {}
    for key in FEEDBACK:
        if key not in table:
            raise ValueError(f"[gains] {key}: missing")
        v = np.atleast_1d(np.asarray(table[key], dtype=float))
        if v.size not in (1, n):
            raise ValueError(f"[gains] {key}: expected 1 or {n} values, got {v.size}")
        vals[key] = jnp.asarray(np.broadcast_to(v, (n,)))
    return Gains(**vals)
