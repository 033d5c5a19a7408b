"""Pytrees shared by the whole package: the static-topology ``Model`` and the flowing ``PlantState``.

Conventions (MJX / Pinocchio style): topology and discrete choices are static Python data
(``dataclasses.field(metadata={"static": True})``); every physical number is an array leaf, so a
study can perturb it, ``vmap`` over it and differentiate it. ``n`` is the number of joints
(nq == nv == n: serial chain of 1-DOF joints).

Units are SI throughout, with one exception: the valve current ``u`` is in mA (servo-amplifier
convention), so gains m̄ are in mA/(rad/s²) or mA/(m/s²).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, NamedTuple, get_args

import jax
import jax.numpy as jnp

Array = jax.Array


def _static(**kw):
    return dataclasses.field(metadata={"static": True}, **kw)


def _pytree(cls):
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


@_pytree
class RigidBody:
    """Serial-chain rigid-body model (fixed joints already merged into their parent links).

    Body i is the link moved by joint i; its frame is the joint frame of joint i.

    Static:
        joint_types: (n,) 'R' (revolute/continuous) or 'P' (prismatic).
        joint_names: (n,) URDF joint names.
        link_names: (n,) URDF child-link names.
    Arrays:
        parent_R: (n, 3, 3) rotation of joint frame i in body i-1 (body -1 = base).
        parent_p: (n, 3) [m] origin of joint frame i in body i-1.
        axis: (n, 3) unit joint axis in joint frame i.
        mass: (n,) [kg] link mass.
        com: (n, 3) [m] centre of mass in body frame i.
        inertia: (n, 3, 3) [kg m²] rotational inertia about the CoM, body-frame axes.
        armature: (n,) [kg m² or kg] reflected actuator inertia added to M's diagonal.
        tool_R: (3, 3), tool_p: (3,) [m] tool frame in the last body's frame.
        payload_mass: () [kg] point mass at ``payload_p`` in the tool frame.
        payload_p: (3,) [m] payload position in the tool frame.
        gravity: (3,) [m/s²] in the base frame.
        q_min, q_max: (n,) [rad or m] joint limits.
    """

    joint_types: tuple = _static()
    joint_names: tuple = _static()
    link_names: tuple = _static()
    parent_R: Array = None
    parent_p: Array = None
    axis: Array = None
    mass: Array = None
    com: Array = None
    inertia: Array = None
    armature: Array = None
    tool_R: Array = None
    tool_p: Array = None
    payload_mass: Array = None
    payload_p: Array = None
    gravity: Array = None
    q_min: Array = None
    q_max: Array = None

    @property
    def n(self) -> int:
        return len(self.joint_types)

    def replace(self, **kw) -> "RigidBody":
        return dataclasses.replace(self, **kw)


@_pytree
class Hydraulics:
    """One valve-controlled actuator per joint (paper eq. 1-5), all arrays (n,) unless noted.

    A revolute joint is driven by a rotary motor through a gear of ratio ``N``; the prismatic joint
    by a double-acting cylinder (``D`` = piston area, ``N`` = 1, ``J_m`` = moving piston mass).

        P_s: () [Pa] supply pressure (one supply unit for the arm).
        rho: () [kg/m³] oil density.
        Cd_w: [m] discharge coefficient C_d times area gradient w.
        K_v: [m/mA] spool displacement per unit current, x_v = K_v u.
        u_max: [mA] servo-amplifier current limit (saturation).
        tau_v: [s] first-order spool time constant (used when the spool lag option is on).
        D: [m³/rad] motor displacement (motor side) or [m²] piston area.
        N: [-] gear ratio, joint speed × N = motor speed.
        eta: [-] mechanical efficiency.
        J_m: [kg m²] rotor inertia (motor side) or [kg] piston mass; felt at the joint as N² J_m.
        V_t: [m³] total compressed oil volume of the actuator and its lines.
        beta_e: [Pa] effective bulk modulus of the oil.
        C_tm: [m³/(s Pa)] total leakage coefficient.
        K_c: [m³/(s Pa)] flow-pressure coefficient of the linearised valve (eq. 2, 4).
        B_m: [N m s/rad or N s/m] viscous damping at the joint (eq. 6).
        P_relief: [Pa] cracking pressure of the cross-port relief valves (|P_L| above it opens).
        K_relief: [m³/(s Pa)] relief flow per Pa of pressure above cracking (full-open slope).
    """

    P_s: Array = None
    rho: Array = None
    Cd_w: Array = None
    K_v: Array = None
    u_max: Array = None
    tau_v: Array = None
    D: Array = None
    N: Array = None
    eta: Array = None
    J_m: Array = None
    V_t: Array = None
    beta_e: Array = None
    C_tm: Array = None
    K_c: Array = None
    B_m: Array = None
    P_relief: Array = None
    K_relief: Array = None

    def replace(self, **kw) -> "Hydraulics":
        return dataclasses.replace(self, **kw)


@_pytree
class Nonlinearities:
    """Parameters of the paper's nonlinearities (all (n,)); each is switched on by ``PlantOptions``.

        dead_zone: [mA] half-width of the valve's null dead band (the spool's lap over K_v).
        hysteresis: [mA] the valve's hysteresis as data sheets give it: the full width of the
            loop between the rising and the falling branch, cycled over ± rated current.
        threshold: [mA] the valve's threshold as data sheets give it: the current change that
            reverses the output (≤ hysteresis; ``nonlinearities.hysteresis_radii``).
        smooth_u: [mA] smoothing width of the dead-zone / play corners.
        F_c: [N m or N] Coulomb friction level.
        F_s: [N m or N] static (breakaway) friction level, >= F_c.
        v_s: [rad/s or m/s] Stribeck velocity.
        v_eps: [rad/s or m/s] smoothing velocity of the smooth model's friction sign (tanh(v / v_eps)).
        encoder_noise: [rad or m] standard deviation of position measurement noise.
        encoder_res: [rad or m] encoder resolution (quantisation step; 0: none).
        J_min: [kg m² or kg] lower bound of the joint's inertia M_ii over the workspace (no
            payload), used by the linearly implicit step of the smooth friction model; set by
            ``arm.build_model``.
    """

    dead_zone: Array = None
    hysteresis: Array = None
    threshold: Array = None
    smooth_u: Array = None
    F_c: Array = None
    F_s: Array = None
    v_s: Array = None
    v_eps: Array = None
    encoder_noise: Array = None
    encoder_res: Array = None
    J_min: Array = None

    def replace(self, **kw) -> "Nonlinearities":
        return dataclasses.replace(self, **kw)


@_pytree
class Model:
    """The whole plant: rigid body, actuators, nonlinearity parameters."""

    body: RigidBody = None
    hyd: Hydraulics = None
    nl: Nonlinearities = None

    @property
    def n(self) -> int:
        return self.body.n

    def replace(self, **kw) -> "Model":
        return dataclasses.replace(self, **kw)


Flow = Literal["nonlinear", "linear"]
Integrator = Literal["semi_implicit_euler", "rk4"]
DitherWaveform = Literal["sine", "square", "triangle"]
FrictionModel = Literal["stick", "smooth"]
FLOWS = get_args(Flow)
DITHER_WAVEFORMS = get_args(DitherWaveform)
INTEGRATORS = get_args(Integrator)
FRICTION_MODELS = get_args(FrictionModel)


@dataclasses.dataclass(frozen=True)
class PlantOptions:
    """Static (hashable) plant choices; dispatched with plain Python ``if``.

    The defaults are the realistic nominal plant (``arms/ARM.md``, "Nominal plant"); the paper's
    uncertain nonlinearities (dead zone, hysteresis, friction) are off in it and switched on by
    robustness studies. ``PlantOptions.ideal()`` is the idealised plant of the paper's equations
    alone (no valve dynamics, exact sensor, no relief valve, constant efficiency).

        flow: 'nonlinear' (eq. 1 with leakage, default) or 'linear' (eq. 2 / 4).
        spool_lag: first-order spool dynamics x_v' = (K_v u - x_v) / tau_v (servo-valve bandwidth).
        relief: cross-port relief valves at ``hyd.P_relief`` (smooth, integrated implicitly).
        directional_eta: the efficiency η reduces the torque when the actuator drives its load and
            raises the torque needed when the load drives it back (η^±1), so no energy is created;
            False: τ = η N D P_L always (paper eq. 5).
        quantise: the encoder reads positions in steps of ``nl.encoder_res``.
        encoder_noise: ``rollout`` adds encoder noise (std ``nl.encoder_noise``, seed
            ``noise_seed``) to the measured positions when no noise is passed to it.
        noise_seed: PRNG seed of that nominal encoder noise.
        dead_zone, hysteresis, friction: the paper's nonlinearities (off in the nominal plant).
        hysteresis_plays: plays of the valve's Prandtl–Ishlinskii hysteresis (>= 2; the valve
            memory is (hysteresis_plays, n)).
        dither_mA: [mA] amplitude (peak) of the valve driver's dither, added to the current inside
            the control period and resolved by the substeps (0: none).
        dither_hz: [Hz] dither frequency, below the substeps' Nyquist frequency substeps/(2L).
        dither_waveform: 'sine', 'square' or 'triangle'.
        friction_model: 'stick' (default): Coulomb/Stribeck friction that holds a joint at rest up
            to F_s, an implicit impulse in the semi-implicit Euler step (``hydrojax.stiction``;
            not with 'rk4'); 'smooth': F(v) = level(v)·tanh(v/v_eps), zero at rest (a held joint
            creeps), integrated linearly implicitly with ``nl.J_min``.
        integrator: 'semi_implicit_euler' or 'rk4'. substeps: plant steps per control period.
    """

    flow: Flow = "nonlinear"
    spool_lag: bool = True
    relief: bool = True
    directional_eta: bool = True
    quantise: bool = True
    encoder_noise: bool = True
    noise_seed: int = 0
    dead_zone: bool = False
    hysteresis: bool = False
    friction: bool = False
    hysteresis_plays: int = 4
    dither_mA: float = 0.0
    dither_hz: float = 0.0
    dither_waveform: DitherWaveform = "sine"
    friction_model: FrictionModel = "stick"
    integrator: Integrator = "semi_implicit_euler"
    substeps: int = 1

    def __post_init__(self):
        if self.flow not in FLOWS:
            raise ValueError(f"PlantOptions.flow must be one of {FLOWS}, got {self.flow!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"PlantOptions.integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
        if self.friction_model not in FRICTION_MODELS:
            raise ValueError(f"PlantOptions.friction_model must be one of {FRICTION_MODELS}, "
                             f"got {self.friction_model!r}")
        if self.friction is True and self.friction_model == "stick" and self.integrator == "rk4":
            raise ValueError("PlantOptions.friction_model 'stick' (sticking friction, an impulse of the "
                             "semi-implicit Euler step) does not run with integrator 'rk4': use integrator "
                             "'semi_implicit_euler', or friction_model 'smooth' with 'rk4'")
        if not (isinstance(self.substeps, int) and not isinstance(self.substeps, bool) and self.substeps >= 1):
            raise ValueError(f"PlantOptions.substeps must be an integer >= 1, got {self.substeps!r}")
        if not (isinstance(self.noise_seed, int) and not isinstance(self.noise_seed, bool) and self.noise_seed >= 0):
            raise ValueError(f"PlantOptions.noise_seed must be an integer >= 0, got {self.noise_seed!r}")
        if not (isinstance(self.hysteresis_plays, int) and not isinstance(self.hysteresis_plays, bool)
                and 2 <= self.hysteresis_plays <= 64):
            raise ValueError(f"PlantOptions.hysteresis_plays must be an integer in [2, 64], got {self.hysteresis_plays!r}")
        if self.dither_waveform not in DITHER_WAVEFORMS:
            raise ValueError(f"PlantOptions.dither_waveform must be one of {DITHER_WAVEFORMS}, got {self.dither_waveform!r}")
        for name in ("dither_mA", "dither_hz"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"PlantOptions.{name} must be a finite number >= 0, got {v!r}")
        if self.dither_mA > 0 and not self.dither_hz > 0:
            raise ValueError(f"PlantOptions.dither_hz must be > 0 when dither_mA > 0, got {self.dither_hz!r}")
        for name in ("spool_lag", "relief", "directional_eta", "quantise", "encoder_noise", "dead_zone",
                     "hysteresis", "friction"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"PlantOptions.{name} must be true or false, got {getattr(self, name)!r}")

    @classmethod
    def ideal(cls, **kw) -> "PlantOptions":
        """The idealised plant (the paper's equations only): no spool lag, no relief valve,
        constant efficiency, an exact noise-free sensor; ``kw`` overrides any field."""
        base = dict(spool_lag=False, relief=False, directional_eta=False, quantise=False, encoder_noise=False)
        base.update(kw)
        return cls(**base)


class PlantState(NamedTuple):
    """Continuous plant state.

    q: (n,) [rad or m] joint positions.
    v: (n,) [rad/s or m/s] joint velocities.
    P_L: (n,) [Pa] load pressure difference across each actuator.
    x_v: (n,) [m] spool displacement (a state only with the spool lag; else it tracks K_v u).
    """

    q: Array
    v: Array
    P_L: Array
    x_v: Array


def zeros_state(n: int, dtype=None) -> PlantState:
    z = jnp.zeros((n,), dtype=dtype)
    return PlantState(z, z, z, z)
