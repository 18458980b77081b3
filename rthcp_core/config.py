"""Every tunable number of rthcp, as typed dataclasses: the whole truth in one file.

The YAML files in ``config/`` and the CLI flags are derived from these classes. Each
class validates itself in ``__post_init__`` so an invalid value is refused where it is
loaded, with the field and the value named.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import yaml


class ConfigError(ValueError):
    """A configuration value a user must fix; the message names the field and value."""


def _require(ok: bool, name: str, value: Any, rule: str) -> None:
    if not ok:
        raise ConfigError(f"{name} = {value!r}: {rule}")


def param(default: Any = dataclasses.MISSING, help: str = "", *,
          factory: Callable[[], Any] | None = None) -> Any:
    """A dataclass field and its one-line description (``help``, with units), which the
    ROS parameter descriptors and every ``--help`` list show; ``factory`` builds a mutable
    default (a list, a dict, a nested config)."""
    metadata = {"help": help}
    if factory is not None:
        return field(default_factory=factory, metadata=metadata)
    return field(default=default, metadata=metadata)


@functools.lru_cache(maxsize=None)
def _int_fields(cls: type) -> frozenset[str]:
    """The fields of dataclass ``cls`` annotated ``int``."""
    return frozenset(name for name, hint in typing.get_type_hints(cls).items() if hint is int)


def _check_numbers(obj: Any, names: tuple[str, ...], bound: str, prefix: str | None) -> None:
    """Each named field a finite number above (``bound`` "> 0") or at least (">= 0") zero;
    an ``int`` field an integer (a config built in code, not from YAML, could pass 2.5 and
    fail later in range()). bool is no number here. ``prefix`` None names the field
    ``Class.field``; a node parameter passes "" (its ROS name is the bare field name)."""
    ints = _int_fields(type(obj))
    for name in names:
        value = getattr(obj, name)
        where = f"{type(obj).__name__}.{name}" if prefix is None else prefix + name
        if name in ints:
            _require(isinstance(value, numbers.Integral) and not isinstance(value, bool)
                     and (value > 0 if bound == "> 0" else value >= 0), where, value,
                     f"must be an integer {bound}")
            continue
        _require(isinstance(value, numbers.Real) and not isinstance(value, bool)
                 and math.isfinite(value) and (value > 0 if bound == "> 0" else value >= 0),
                 where, value, f"must be a finite number {bound}")


def _positive(obj: Any, *names: str, prefix: str | None = None) -> None:
    _check_numbers(obj, names, "> 0", prefix)


def _non_negative(obj: Any, *names: str, prefix: str | None = None) -> None:
    _check_numbers(obj, names, ">= 0", prefix)


@dataclass
class FurutaParams:
    """Physical parameters (SI) of the Qube-Servo-2-class Furuta pendulum (the paper's
    values: docs/paper.md)."""

    rotor_length_m: float = param(0.085, "L_r")
    pendulum_length_m: float = param(0.129, "L_p")
    rotor_mass_kg: float = param(0.095, "m_r")
    pendulum_mass_kg: float = param(0.024, "m_p")
    rotor_inertia_kgm2: float = param(2.3060e-4, "J_1")
    pendulum_inertia_kgm2: float = param(1.3313e-4, "J_2")
    motor_resistance_ohm: float = param(8.4, "R_m")
    torque_constant_nm_per_a: float = param(0.042, "k_t")
    back_emf_v_s_per_rad: float = param(0.042, "k_m (0 disables back-EMF braking)")
    gravity_m_s2: float = param(9.8, "g")

    def __post_init__(self) -> None:
        _positive(self, "rotor_length_m", "pendulum_length_m", "rotor_mass_kg",
                  "pendulum_mass_kg", "rotor_inertia_kgm2", "pendulum_inertia_kgm2",
                  "motor_resistance_ohm", "torque_constant_nm_per_a")
        _non_negative(self, "back_emf_v_s_per_rad", "gravity_m_s2")

    def scaled(self, factors: dict[str, float]) -> "FurutaParams":
        """A copy with some parameters multiplied by factors (the twin's parameter errors)."""
        return dataclasses.replace(self, **{k: getattr(self, k) * v for k, v in factors.items()})


#: how the state's rates are formed from the encoder angles (sensing.rate_estimator)
VELOCITY_ESTIMATES = ("filter", "midpoint")


@dataclass
class TaskConfig:
    """The swing-up task shared by the twin, the planner and the learner."""

    period_s: float = param(0.02, "control period dt (50 Hz)")
    episode_steps: int = param(500, "10 s episodes")
    max_voltage_v: float = param(4.0, "V = max_voltage_v * a, a in [-1, 1]")
    reset_noise: float = param(0.1, "initial state components uniform in +-reset_noise")
    rotor_limit_cos: float = param(-0.4, "terminate when cos(theta) < this (about +-113.6 deg)")
    success_return: float = param(300.0, "the paper's threshold reward")
    velocity_estimate: str = param(
        "midpoint", "rates in the state: 'midpoint' (the finite difference advanced half a "
        "tick with the prior: a third of the filter's error) or 'filter' (the robot's velocity "
        "filter: the paper's state)")

    def __post_init__(self) -> None:
        _positive(self, "period_s", "episode_steps", "max_voltage_v")
        _non_negative(self, "reset_noise")
        _require(-1.0 < self.rotor_limit_cos < 1.0, "TaskConfig.rotor_limit_cos",
                 self.rotor_limit_cos, "must lie in (-1, 1)")
        _require(math.isfinite(self.success_return), "TaskConfig.success_return",
                 self.success_return, "must be a finite return (the paper's: 300)")
        _require(self.velocity_estimate in VELOCITY_ESTIMATES, "TaskConfig.velocity_estimate",
                 self.velocity_estimate, f"must be one of {VELOCITY_ESTIMATES}")


@dataclass
class TwinConfig:
    """The simulated twin: true dynamics plus the effects the analytic prior leaves out.

    Defaults make the prior wrong the way the paper says the robot makes it wrong:
    friction, encoder-cable spring and damping, actuator lag, parameter errors, and
    quantised encoders with filtered velocities. Set a term to 0 to switch it off.
    """

    substeps: int = param(10, "internal integration at period_s / substeps")
    rotor_viscous_nms: float = param(5.0e-4, "c_r")
    pendulum_viscous_nms: float = param(5.0e-5, "c_p")
    rotor_coulomb_nm: float = param(1.0e-3, "dry friction on the rotor joint")
    pendulum_coulomb_nm: float = param(5.0e-5, "dry friction on the pendulum joint")
    cable_stiffness_nm_per_rad: float = param(1.5e-3, "encoder cable pulls the rotor to centre")
    cable_damping_nms: float = param(2.0e-4, "encoder cable damping on the rotor")
    actuator_lag_s: float = param(0.005, "first-order lag of the motor voltage")
    param_errors: dict[str, float] = field(default_factory=lambda: {
        "pendulum_mass_kg": 1.08, "rotor_inertia_kgm2": 1.12,
        "pendulum_inertia_kgm2": 1.06, "motor_resistance_ohm": 1.05})
    encoder_counts: int = param(2048, "counts per revolution; 0 = exact angles")
    velocity_cutoff_rad_s: float = param(50.0, "robot's velocity filter; 0 = true velocities")
    angle_noise_counts: float = param(0.3, "Gaussian sensor noise (std, in counts)")

    def __post_init__(self) -> None:
        _positive(self, "substeps")
        _non_negative(self, "rotor_viscous_nms", "pendulum_viscous_nms", "rotor_coulomb_nm",
                      "pendulum_coulomb_nm", "cable_stiffness_nm_per_rad", "cable_damping_nms",
                      "actuator_lag_s", "encoder_counts", "velocity_cutoff_rad_s",
                      "angle_noise_counts")
        known = {f.name for f in dataclasses.fields(FurutaParams)}
        for key, factor in self.param_errors.items():
            _require(key in known, "TwinConfig.param_errors", key,
                     f"unknown parameter; known: {sorted(known)}")
            _require(isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 0,
                     f"TwinConfig.param_errors.{key}", factor, "must be a finite factor > 0")

    @classmethod
    def ideal(cls) -> "TwinConfig":
        """The twin with every unmodeled effect off: it then matches the prior."""
        return cls(rotor_viscous_nms=0.0, pendulum_viscous_nms=0.0, rotor_coulomb_nm=0.0,
                   pendulum_coulomb_nm=0.0, cable_stiffness_nm_per_rad=0.0,
                   cable_damping_nms=0.0, actuator_lag_s=0.0, param_errors={},
                   encoder_counts=0, velocity_cutoff_rad_s=0.0, angle_noise_counts=0.0)


@dataclass
class ModelConfig:
    """Dynamics model: analytic prior + residual MLP ("hybrid"), or a pure MLP ("mlp")."""

    kind: str = param("hybrid", '"hybrid" | "mlp"')
    hidden_units: int = param(16, "width of each hidden layer of the MLP")
    hidden_layers: int = param(4, "hidden layers of the MLP (the paper's: 4 of 16)")
    prior_substeps: int = param(1, "RK4 steps of the prior per control period")
    learning_rate: float = param(1e-3, "Adam step size of the model fit")
    batch_size: int = param(256, "training windows per model gradient step")
    fit_epochs: int = param(30, "passes over the real data per refit (capped below)")
    max_fit_steps: int = param(2000, "gradient steps per refit, at most")
    rollout_steps: int = param(3, "multi-step loss horizon during fitting")
    aphynity_lambda0: float = param(1.0, "initial lambda, the weight of the prediction loss")
    aphynity_tau: float = param(1.0, "lambda += tau * prediction loss, each step")

    def __post_init__(self) -> None:
        _require(self.kind in ("hybrid", "mlp"), "ModelConfig.kind", self.kind,
                 "must be 'hybrid' or 'mlp'")
        _positive(self, "hidden_units", "hidden_layers", "prior_substeps", "learning_rate",
                  "batch_size", "fit_epochs", "max_fit_steps", "rollout_steps")
        _non_negative(self, "aphynity_lambda0", "aphynity_tau")


@dataclass
class TD3Config:
    """TD3 actor-critic (Fujimoto et al.), the paper's settings but ``tau``: twice the
    paper's 0.005, so that the critics come near their long-run value within a 20k-step budget
    (docs/design.md, "Target-network rate")."""

    hidden_sizes: list[int] = param(factory=lambda: [400, 300], help="hidden layer widths")
    actor_lr: float = param(1e-3, "Adam step size of the actor")
    critic_lr: float = param(1e-3, "Adam step size of the two critics")
    gamma: float = param(0.99, "discount per control period")
    tau: float = param(0.01, "Polyak rate of the target networks, per actor update")
    policy_noise: float = param(0.2, "std of the target-policy smoothing noise (normalised)")
    noise_clip: float = param(0.5, "that smoothing noise is clipped to +-this")
    policy_delay: int = param(2, "critic updates per actor and target update")
    batch_size: int = param(256, "transitions per TD3 update")
    exploration_noise_start: float = param(0.5,
                                           "std of the exploration noise at step 0 (normalised)")
    exploration_noise_end: float = param(
        0.1, "std of the exploration noise once decayed (linearly)")
    exploration_decay_steps: int = param(15000, "environment steps over which that noise decays")
    # not in the paper: without it the actor can saturate for good (tanh' ~ 0 while Adam
    # goes on pushing outwards): 3 of 13 runs without it did, and their critics learned a
    # bang-bang policy's values
    actor_preactivation_l2: float = param(1e-3,
                                          "weight of mean(pre-tanh^2) in the actor loss; 0 = off")

    def __post_init__(self) -> None:
        _require(len(self.hidden_sizes) >= 1 and all(isinstance(h, int) and h > 0
                                                     for h in self.hidden_sizes),
                 "TD3Config.hidden_sizes", self.hidden_sizes, "must be a list of positive ints")
        _positive(self, "actor_lr", "critic_lr", "tau", "policy_delay", "batch_size",
                  "exploration_decay_steps")
        _non_negative(self, "policy_noise", "noise_clip", "exploration_noise_start",
                      "exploration_noise_end", "actor_preactivation_l2")
        _require(0.0 <= self.gamma <= 1.0, "TD3Config.gamma", self.gamma, "must lie in [0, 1]")
        _require(self.tau <= 1.0, "TD3Config.tau", self.tau, "must be <= 1")


@dataclass
class PlannerConfig:
    """Hybrid CEM with d-step MPC: P samples, a share from pi, I iterations, horizon H^p."""

    population: int = param(500, "P")
    policy_samples: int = param(50, "of P, rolled out with pi through the model")
    iterations: int = param(3, "I")
    horizon: int = param(5, "H^p")
    elites: int = param(50, "best sequences refitting the sampling distribution")
    temperature: float = param(0.5, "softmax weight of elites by return")
    init_std: float = param(0.5, "sampling std of the first iteration (normalised action)")
    min_std: float = param(0.05, "floor of the sampling std refitted from the elites")
    policy_noise_std: float = param(0.1, "noise on pi's actions in its share of the population")
    gamma: float = param(0.99, "discount, and gamma^H on the terminal min(Q1, Q2)")
    warm_start: bool = param(True, "start from the previous plan's mean, shifted")
    dtype: str = param("float32", '"float32" | "bfloat16" (autocast for the networks)')
    threads: int = param(1, "torch intra-op threads while planning")
    torch_compile: bool = param(True,
                                "torch.compile the plan (needs g++; else falls back to eager)")

    def __post_init__(self) -> None:
        _require(isinstance(self.torch_compile, bool), "PlannerConfig.torch_compile",
                 self.torch_compile, "must be true or false")
        _positive(self, "population", "iterations", "horizon", "elites", "temperature",
                  "init_std", "threads")
        _non_negative(self, "policy_samples", "min_std", "policy_noise_std")
        _require(self.elites <= self.population, "PlannerConfig.elites", self.elites,
                 f"must be <= population ({self.population})")
        _require(self.policy_samples <= self.population, "PlannerConfig.policy_samples",
                 self.policy_samples, f"must be <= population ({self.population})")
        _require(0.0 <= self.gamma <= 1.0, "PlannerConfig.gamma", self.gamma,
                 "must lie in [0, 1]")
        _require(self.dtype in ("float32", "bfloat16"), "PlannerConfig.dtype", self.dtype,
                 "must be 'float32' or 'bfloat16'")


@dataclass
class ScheduleConfig:
    """RT-HCP learning schedule (paper Sec. IV-B), tuned for a 20k-step budget."""

    total_steps: int = param(20000, "headless: run length; ROS learner: sizes D_real only")
    learning_starts: int = param(1000, "TD3 updates begin once this many transitions exist")
    updates_per_step: int = param(1, "TD3 updates on real data per environment step")
    model_fit_every: int = param(1000, "N: refit the model every N steps")
    model_fit_first: int = param(500, "first refit once this many transitions exist")
    imagination_every: int = param(1000, "refine pi on imagined rollouts every this many steps")
    imagination_rollouts: int = param(256, "start states drawn from real data")
    imagination_horizon: int = param(10, "model steps of each imagined rollout")
    imagination_updates: int = param(1000, "TD3 updates on imagined data per refinement")
    eval_every: int = param(2500, "headless only (ROS: ignored): evaluate every N steps")
    eval_episodes: int = param(5, "headless only (ROS: ignored): episodes per evaluation")
    final_eval_episodes: int = param(10,
                                     "headless only (ROS: ignored): last evaluation's episodes")
    checkpoint_every: int = param(5000, "headless only (ROS: ignored): checkpoint every N steps")
    stop_return: float = param(
        0.0, "headless only (ROS: ignored): stop at this eval return (0 = never)")
    background_eval: bool = param(
        True, "headless only (ROS: ignored): evaluate in a second process beside the training "
        "(the same rows as in line); in line when stop_return is set")

    def __post_init__(self) -> None:
        _positive(self, "total_steps", "updates_per_step", "model_fit_every", "eval_every",
                  "eval_episodes", "final_eval_episodes", "checkpoint_every",
                  "imagination_every", "imagination_horizon")
        _non_negative(self, "learning_starts", "model_fit_first", "imagination_rollouts",
                      "imagination_updates", "stop_return")
        _require(isinstance(self.background_eval, bool), "ScheduleConfig.background_eval",
                 self.background_eval, "must be true or false")


@dataclass
class PETSConfig:
    """RT-PETS, the paper's probabilistic-ensemble baseline: PETS (Chua et al., 2018) planned
    with the same d-step MPC as RT-HCP (rthcp_core.agent.pets).

    The defaults are PETS's published settings; the paper runs PETS with them and sets only
    its horizon (H^p = 15). At these sizes one decision is about 7e10 multiply-adds (8 s on
    one CPU core): ``cpu_preset`` is the variant that decides within two control periods.
    """

    members: int = param(5, "ensemble members, each fitted on its own bootstrap resample")
    hidden_units: int = param(200, "width of each hidden layer of every member")
    hidden_layers: int = param(4, "hidden layers of every member (SiLU)")
    learning_rate: float = param(1e-3, "Adam step size of the ensemble fit")
    batch_size: int = param(256, "transitions per member per gradient step")
    weight_decay: list[float] = param(
        factory=lambda: [2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4],
        help="L2 weight of each layer's weights, input to output (hidden_layers + 1 values, "
        "or one for all)")
    logvar_bound_weight: float = param(
        0.01, "weight of sum(max_logvar) - sum(min_logvar) in the loss (keeps the soft "
        "log-variance bounds tight)")
    fit_epochs: int = param(5, "passes over each member's bootstrap resample per refit")
    max_fit_steps: int = param(5000, "gradient steps per refit, at most")
    holdout_share: float = param(
        0.0, "share of the transitions kept out of the fit to report its error (0 = none)")
    particles: int = param(
        20, "TS-infinity particles per candidate, each bound to one member for the whole "
        "horizon (a multiple of members)")
    horizon: int = param(15, "H^p (the paper's for RT-PETS)")
    population: int = param(400, "CEM candidate sequences per iteration")
    iterations: int = param(5, "CEM iterations, at most (see stop_variance)")
    elite_share: float = param(0.1, "share of the population refitting the sampling mean/var")
    alpha: float = param(
        0.1, "CEM smoothing: mean, var = alpha * old + (1 - alpha) * the elites'")
    init_std: float = param(
        0.5, "sampling std at the start of each plan (normalised action: a quarter of the "
        "range, as PETS)")
    stop_variance: float = param(
        1e-3, "stop iterating once every sampling variance is below this (0 = never)")
    warm_start: bool = param(True, "start from the previous plan's mean, shifted")
    threads: int = param(1, "torch intra-op threads while planning")

    def __post_init__(self) -> None:
        _positive(self, "members", "hidden_units", "hidden_layers", "learning_rate",
                  "batch_size", "fit_epochs", "max_fit_steps", "particles", "horizon",
                  "population", "iterations", "elite_share", "init_std", "threads")
        _non_negative(self, "logvar_bound_weight", "holdout_share", "alpha", "stop_variance")
        _require(isinstance(self.warm_start, bool), "PETSConfig.warm_start", self.warm_start,
                 "must be true or false")
        _require(self.elite_share <= 1.0, "PETSConfig.elite_share", self.elite_share,
                 "must lie in (0, 1]")
        _require(self.alpha < 1.0, "PETSConfig.alpha", self.alpha,
                 "must lie in [0, 1): at 1 the sampling distribution never moves")
        _require(self.holdout_share < 1.0, "PETSConfig.holdout_share", self.holdout_share,
                 "must lie in [0, 1): something must be left to fit on")
        _require(self.particles % self.members == 0, "PETSConfig.particles", self.particles,
                 f"must be a multiple of members ({self.members}): TS-infinity binds as many "
                 "particles to every member")
        decay = self.weight_decay
        _require(isinstance(decay, list) and len(decay) in (1, self.hidden_layers + 1)
                 and all(isinstance(w, numbers.Real) and not isinstance(w, bool)
                         and math.isfinite(w) and w >= 0 for w in decay),
                 "PETSConfig.weight_decay", decay,
                 f"must be a list of finite numbers >= 0, one per layer (hidden_layers + 1 = "
                 f"{self.hidden_layers + 1}) or one for all")

    @property
    def elites(self) -> int:
        """Elite count: elite_share of the population, at least one (PETS: 40 of 400)."""
        return max(1, round(self.elite_share * self.population))

    def layer_weight_decay(self) -> list[float]:
        """The L2 weight of each of the hidden_layers + 1 layers."""
        if len(self.weight_decay) == 1:
            return [float(self.weight_decay[0])] * (self.hidden_layers + 1)
        return [float(w) for w in self.weight_decay]

    @classmethod
    def cpu_preset(cls) -> "PETSConfig":
        """PETS scaled to decide in real time on one CPU core: hidden layers of 16 (the
        width of the project's MLP model), 5 particles (one per member), 100 candidates; the
        ensemble size, depth, horizon, iterations, elite share and smoothing stay published.

        Measured at d = 3 on AMD EPYC Zen 3, 1 thread (torch 2.13, eager, a fitted
        ensemble): 30 ms median per decision (p90 35 to 45 ms on a shared machine), 38 M
        multiply-adds. That time is mostly the fixed cost of the ~100 sequential network
        steps of a decision (5 iterations x 15 steps, the pending actions, scoring the
        plan), so narrower networks or smaller populations gain little.
        """
        return cls(hidden_units=16, particles=5, population=100)


@dataclass
class SafetyConfig:
    """Limits the bridge enforces on every backend (rthcp_core.graph.safety is their one home)."""

    max_voltage_v: float = param(4.0, "|command| above this is over-voltage")
    over_voltage: str = param("zero", '"zero": refuse (0 V); "clamp": saturate at max')
    rotor_limit_rad: float = param(2.0, "|theta| beyond: 0 V, episode ends (>= task's limit)")
    rotor_rearm_rad: float = param(1.5, "the trip clears once |theta| is back below this")
    rotor_velocity_limit_rad_s: float = param(30.0,
                                              "|theta_dot| beyond this trips (swing-ups: ~13)")
    pendulum_velocity_limit_rad_s: float = param(50.0,
                                                 "|alpha_dot| beyond this trips (swing-ups: ~17)")
    velocity_rearm_fraction: float = param(0.5, "a velocity trip clears below this share of it")
    command_timeout_ticks: int = param(2, "no command for more than this many ticks: 0 V")
    homing_max_voltage_v: float = param(1.5, "the homing PD never asks for more than this")
    homing_kp_v_per_rad: float = param(3.0, "homing PD: V = kp theta + kd theta_dot")
    homing_kd_v_s_per_rad: float = param(0.3, "homing PD: V = kp theta + kd theta_dot")
    homing_tolerance_rad: float = param(
        0.05, "rotor centred: |theta| below this (and the rate tolerance)")
    homing_rate_tolerance_rad_s: float = param(
        0.2, "rotor centred: |theta_dot| below this (and the angle tolerance)")
    settle_angle_rad: float = param(
        0.05, "pendulum settled: |alpha mod 2 pi| below this (see settle_ticks)")
    settle_rate_rad_s: float = param(
        0.3, "pendulum settled: |alpha_dot| below this (see settle_ticks)")
    settle_ticks: int = param(25, "pendulum settled: both settle limits held this many ticks")
    homing_timeout_s: float = param(30.0, "give up (0 V, report) after this long")

    def __post_init__(self) -> None:
        _positive(self, "max_voltage_v", "rotor_limit_rad", "rotor_rearm_rad",
                  "rotor_velocity_limit_rad_s", "pendulum_velocity_limit_rad_s",
                  "velocity_rearm_fraction", "command_timeout_ticks", "homing_max_voltage_v",
                  "homing_tolerance_rad", "homing_rate_tolerance_rad_s", "settle_angle_rad",
                  "settle_rate_rad_s", "settle_ticks", "homing_timeout_s")
        _non_negative(self, "homing_kp_v_per_rad", "homing_kd_v_s_per_rad")
        _require(self.over_voltage in ("zero", "clamp"), "SafetyConfig.over_voltage",
                 self.over_voltage, "must be 'zero' or 'clamp'")
        _require(self.rotor_rearm_rad < self.rotor_limit_rad, "SafetyConfig.rotor_rearm_rad",
                 self.rotor_rearm_rad, f"must be < rotor_limit_rad ({self.rotor_limit_rad})")
        _require(self.velocity_rearm_fraction < 1.0, "SafetyConfig.velocity_rearm_fraction",
                 self.velocity_rearm_fraction, "must be < 1")
        _require(self.homing_max_voltage_v <= self.max_voltage_v,
                 "SafetyConfig.homing_max_voltage_v", self.homing_max_voltage_v,
                 f"must be <= max_voltage_v ({self.max_voltage_v})")
        _require(self.homing_tolerance_rad < self.rotor_rearm_rad,
                 "SafetyConfig.homing_tolerance_rad", self.homing_tolerance_rad,
                 f"must be < rotor_rearm_rad ({self.rotor_rearm_rad})")


@dataclass
class SerialConfig:
    """The serial link to the pendulum's microcontroller (docs/protocol.md)."""

    port: str = param("/dev/ttyACM0", "serial device of the microcontroller")
    baud: int = param(115200, "ignored by USB CDC; 1 kHz needs >= 460800")
    write_timeout_s: float = param(0.05, "a blocked write counts as the port failing")
    handshake_timeout_s: float = param(1.0, "Hello and Config must be answered within this")
    stall_timeout_s: float = param(0.5, "no valid frame for this long is an outage")
    stall_reopen_s: float = param(2.0, "silent this long (no I/O error): reopen the port")
    reconnect_backoff_s: float = param(0.05, "first retry after an outage, doubled per failure")
    reconnect_backoff_max_s: float = param(1.0, "the doubling stops at this retry interval")
    counts_per_rev: int = param(2048, "both encoders")
    rotor_sign: int = param(1, "+1 / -1: counts -> theta")
    pendulum_sign: int = param(1, "+1 / -1: counts -> alpha")
    watchdog_ms: int = param(100, "firmware: no command for this long -> 0 V")
    period_s: float = param(0.02, "the device tick (velocity filter step)")
    velocity_cutoff_rad_s: float = param(50.0, "the robot's velocity filter (as TwinConfig)")
    spin_before_state_s: float = param(
        0.0, "poll (busy) this long before a State is due and after; "
        "0 = block in select throughout")
    clock_drift_ppm: float = param(
        200.0, "how much slower than the host's the device's clock may run: crystals (Teensy) "
        "< 100, ceramic resonators (Arduino Mega, Uno) up to 5000")

    def __post_init__(self) -> None:
        _require(isinstance(self.port, str) and self.port != "", "SerialConfig.port",
                 self.port, "must be a non-empty device path")
        _positive(self, "baud", "write_timeout_s", "handshake_timeout_s", "stall_timeout_s",
                  "stall_reopen_s", "reconnect_backoff_s", "reconnect_backoff_max_s",
                  "counts_per_rev", "watchdog_ms", "period_s")
        _non_negative(self, "velocity_cutoff_rad_s", "spin_before_state_s", "clock_drift_ppm")
        _require(self.clock_drift_ppm <= 20000, "SerialConfig.clock_drift_ppm",
                 self.clock_drift_ppm, "must be <= 20000 (2 %): no clock is that far off")
        _require(self.spin_before_state_s < 0.5 * self.period_s,
                 "SerialConfig.spin_before_state_s", self.spin_before_state_s,
                 f"must be < half the device period ({0.5 * self.period_s} s)")
        for name in ("rotor_sign", "pendulum_sign"):
            _require(getattr(self, name) in (1, -1), f"SerialConfig.{name}",
                     getattr(self, name), "must be 1 or -1")
        _require(self.stall_reopen_s >= self.stall_timeout_s, "SerialConfig.stall_reopen_s",
                 self.stall_reopen_s, f"must be >= stall_timeout_s ({self.stall_timeout_s})")
        _require(self.reconnect_backoff_max_s >= self.reconnect_backoff_s,
                 "SerialConfig.reconnect_backoff_max_s", self.reconnect_backoff_max_s,
                 f"must be >= reconnect_backoff_s ({self.reconnect_backoff_s}), the first retry")
        _require(self.counts_per_rev < 2 ** 32, "SerialConfig.counts_per_rev",
                 self.counts_per_rev, "must fit in 32 bits")
        _require(10 <= self.watchdog_ms <= 10000, "SerialConfig.watchdog_ms",
                 self.watchdog_ms, "must lie in [10, 10000]")


@dataclass
class TDMPCConfig:
    """RT-TDMPC, the paper's TD-MPC baseline (Hansen, Wang and Su, 2022) with d-step MPC.

    The defaults are TD-MPC's published settings, which the paper keeps ("the original
    hyper-parameters"), except ``seed_steps``: TD-MPC's 5000 random steps would be a quarter
    of this project's 20k-step budget, so 1000 (the TD3 ``learning_starts``) is used.
    ``cpu_preset`` is a smaller variant whose decision fits the control period on a CPU.
    """

    latent_dim: int = param(50, "size of the latent state z")
    encoder_hidden: int = param(256, "width of the encoder's one hidden layer")
    mlp_hidden: int = param(512, "width of the two hidden layers of d, R, Q1, Q2 and pi")
    horizon: int = param(5, "H: planning horizon, and transitions per training subsequence")
    batch_size: int = param(512, "subsequences per update")
    learning_rate: float = param(1e-3, "Adam step size of the model and of pi")
    grad_clip_norm: float = param(10.0, "gradient-norm clip of the model and of pi, per update")
    consistency_coef: float = param(2.0, "weight of the latent consistency loss")
    reward_coef: float = param(0.5, "weight of the reward loss")
    value_coef: float = param(0.1, "weight of the TD (value) loss")
    rho: float = param(0.5, "step t of a subsequence is weighted rho^t")
    gamma: float = param(0.99, "discount per control period")
    tau: float = param(0.01, "Polyak rate of the target encoder and Q heads")
    target_update_every: int = param(2, "updates per Polyak step (TD-MPC: every second)")
    iterations: int = param(6, "MPPI iterations per decision")
    samples: int = param(512, "Gaussian action sequences per MPPI iteration")
    policy_share: float = param(0.05, "pi's trajectories, a share of samples, added to them")
    elites: int = param(64, "best sequences refitting the sampling distribution")
    temperature: float = param(0.5, "elite weights: softmax of temperature * return")
    momentum: float = param(0.1, "weight of the previous mean in each MPPI refit")
    init_std: float = param(2.0, "sampling std of the first iteration; caps the refitted std")
    std_start: float = param(0.5, "floor of the refitted std at training step 0")
    std_end: float = param(0.05, "that floor once annealed (linearly; evaluation uses it)")
    std_decay_steps: int = param(25000, "training steps over which the floor anneals")
    policy_std: float = param(0.05, "std of the clipped noise on pi's actions (plans, targets)")
    policy_noise_clip: float = param(0.3, "that noise is clipped to +-this")
    seed_steps: int = param(1000, "uniform random actions for this many steps, then plans")
    warm_start: bool = param(True, "start from the previous plan's mean, shifted")

    def __post_init__(self) -> None:
        _positive(self, "latent_dim", "encoder_hidden", "mlp_hidden", "horizon", "batch_size",
                  "learning_rate", "grad_clip_norm", "rho", "tau", "target_update_every",
                  "iterations", "samples", "elites", "temperature", "init_std", "std_start",
                  "std_end", "std_decay_steps")
        _non_negative(self, "consistency_coef", "reward_coef", "value_coef", "momentum",
                      "policy_share", "policy_std", "policy_noise_clip", "seed_steps")
        _require(isinstance(self.warm_start, bool), "TDMPCConfig.warm_start", self.warm_start,
                 "must be true or false")
        _require(self.rho <= 1.0, "TDMPCConfig.rho", self.rho, "must lie in (0, 1]")
        _require(0.0 <= self.gamma <= 1.0, "TDMPCConfig.gamma", self.gamma, "must lie in [0, 1]")
        _require(self.tau <= 1.0, "TDMPCConfig.tau", self.tau, "must be <= 1")
        _require(self.momentum < 1.0, "TDMPCConfig.momentum", self.momentum,
                 "must be < 1 (1 would never move the mean)")
        _require(self.policy_share <= 1.0, "TDMPCConfig.policy_share", self.policy_share,
                 "must lie in [0, 1]")
        candidates = self.samples + self.policy_samples
        _require(self.elites <= candidates, "TDMPCConfig.elites", self.elites,
                 f"must be <= samples + pi's trajectories ({candidates})")
        _require(self.std_end <= self.std_start, "TDMPCConfig.std_end", self.std_end,
                 f"must be <= std_start ({self.std_start})")
        _require(self.std_start <= self.init_std, "TDMPCConfig.std_start", self.std_start,
                 f"must be <= init_std ({self.init_std}), the cap of the refitted std")

    @property
    def policy_samples(self) -> int:
        """pi's trajectories per decision, int(policy_share * samples) as in TD-MPC."""
        return int(self.policy_share * self.samples)

    @classmethod
    def cpu_preset(cls) -> "TDMPCConfig":
        """Narrower networks, fewer samples and iterations, so that a decision takes about
        one control period on one CPU core.

        Measured (eager torch, d = 2, median of 60 decisions, beside other work on the
        machine) on an AMD EPYC Zen 3, 1 thread: 18 to 25 ms per decision (17 ms at best),
        for 0.11 G multiply-adds of the networks (``tdmpc.decision_floor_flops``); one
        update of 512 subsequences takes about 120 ms there. The published settings cost
        12 G multiply-adds, 0.7 to 0.8 s a decision. The paper's RT-TDMPC took 47 ms.
        """
        return cls(mlp_hidden=96, samples=128, elites=32, iterations=4)


#: the four methods of the paper: RunConfig.algorithm
ALGORITHMS = ("rthcp", "td3", "rtpets", "rttdmpc")
#: where each planning method keeps its horizon H^p (the bound on d)
HORIZON_FIELDS = {"rthcp": "planner.horizon", "rtpets": "pets.horizon",
                  "rttdmpc": "tdmpc.horizon"}


@dataclass
class RunConfig:
    """One training run: algorithm, delay handling and every section above."""

    algorithm: str = param("rthcp", '"rthcp" | "td3" | "rtpets" | "rttdmpc"')
    seed: int = param(0, "base seed: network init, sampling, twin episodes")
    delay_steps: int = param(0, "d = H_e; 0 = calibrate (H_e,min from measured T_i)")
    inference_jitter: bool = param(False, "draw each T_i from the measured distribution")
    torch_threads: int = param(1, "torch intra-op threads (planning: planner.threads)")
    task: TaskConfig = field(default_factory=TaskConfig)
    physics: FurutaParams = field(default_factory=FurutaParams)
    twin: TwinConfig = field(default_factory=TwinConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    td3: TD3Config = field(default_factory=TD3Config)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    pets: PETSConfig = field(default_factory=PETSConfig)
    tdmpc: TDMPCConfig = field(default_factory=TDMPCConfig)

    def __post_init__(self) -> None:
        _require(self.algorithm in ALGORITHMS, "RunConfig.algorithm", self.algorithm,
                 f"must be one of {ALGORITHMS}")
        _non_negative(self, "delay_steps", "seed")
        _positive(self, "torch_threads")
        if self.algorithm == "td3":
            _require(self.delay_steps <= 1, "RunConfig.delay_steps", self.delay_steps,
                     "must be 0 (calibrate) or 1 for the TD3 baseline: it decides one action "
                     "at a time, so d > 1 would leave d - 1 ticks of every d at the fallback")
        else:
            section = HORIZON_FIELDS[self.algorithm]
            _require(self.delay_steps <= self.plan_horizon, "RunConfig.delay_steps",
                     self.delay_steps, f"must be <= {section} ({self.plan_horizon}): "
                     "a plan of H^p actions cannot feed d > H^p ticks")
        _require(self.planner.gamma == self.td3.gamma, "PlannerConfig.gamma",
                 self.planner.gamma, f"must equal td3.gamma ({self.td3.gamma}): the planner's "
                 "gamma^H min(Q1, Q2) bootstrap completes the sum the critics learned")

    @property
    def plan_horizon(self) -> int:
        """H^p of the run's method: the actions one decision plans (TD3: one), so the
        largest d it can run at."""
        if self.algorithm == "td3":
            return 1
        section, name = HORIZON_FIELDS[self.algorithm].split(".")
        return getattr(getattr(self, section), name)


# --------------------------------------------------------------------------- loading

def from_dict(cls: type, data: dict[str, Any], where: str = "") -> Any:
    """Build dataclass ``cls`` from a plain mapping, refusing unknown keys and bad types."""
    prefix = where or cls.__name__
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix} = {data!r}: must be a mapping")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    # keys of mixed types (YAML 1.1 reads on/off/yes/no as booleans) do not sort together
    unknown = sorted(set(data) - names, key=repr)
    if unknown:
        raise ConfigError(f"{prefix}: unknown key(s) {unknown}; known: {sorted(names)}")
    kwargs = {key: _coerce(hints[key], value, f"{prefix}.{key}") for key, value in data.items()}
    return cls(**kwargs)


def _coerce(hint: Any, value: Any, name: str) -> Any:
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, name)
    origin = typing.get_origin(hint)
    if origin is list:
        if value is None:       # what a ROS parameter given as [] (no element type) reads as
            raise ConfigError(f"{name} is empty or unset (None; a ROS parameter given as [] "
                              "arrives so): must be a list of values")
        if not isinstance(value, list):
            raise ConfigError(f"{name} = {value!r}: must be a list")
        (item,) = typing.get_args(hint)
        return [_coerce(item, v, f"{name}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{name} = {value!r}: must be a mapping")
        _, item = typing.get_args(hint)
        return {k: _coerce(item, v, f"{name}.{k}") for k, v in value.items()}
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name} = {value!r}: must be true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} = {value!r}: must be an integer")
        if abs(value) >= 2 ** 63:   # torch, numpy and ROS parameters stop at 64 bits
            raise ConfigError(f"{name} = {str(value)[:12]}... ({len(str(value))} digits): "
                              "beyond the 64-bit integer range")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name} = {value!r}: must be a number")
        try:
            return float(value)
        except OverflowError:
            raise ConfigError(f"{name} = {str(value)[:12]}... ({len(str(value))} digits): "
                              "beyond the range of a number (about 1.8e308)") from None
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name} = {value!r}: must be a string")
        return value
    return value


def to_dict(config: Any) -> dict[str, Any]:
    """Plain nested dict of a config (for YAML, checkpoints and printing a run)."""
    return dataclasses.asdict(config)


class _StrictLoader(yaml.SafeLoader):
    """safe_load, but a key given twice is an error: YAML would keep the last silently."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def load_config(path: str | Path | None = None, cls: type = RunConfig) -> Any:
    """Load a YAML file into ``cls`` (defaults for absent keys); None gives the defaults."""
    if path is None:
        return cls()
    path = Path(path)
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_StrictLoader) or {}
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r}: not found") from None
    except OSError as exc:      # a directory, no permission, an I/O error
        raise ConfigError(f"config file {str(path)!r}: cannot be read "
                          f"({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {str(path)!r}: not UTF-8 text (byte {exc.start}: "
                          f"{exc.reason})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {str(path)!r}: not valid YAML ({exc})") from None
    except ValueError as exc:   # e.g. an integer of more digits than Python converts
        raise ConfigError(f"config file {str(path)!r}: a value cannot be read ({exc})") \
            from None
    return from_dict(cls, data, cls.__name__)
