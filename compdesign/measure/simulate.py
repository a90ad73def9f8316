"""Time-domain virtual experiment of the sampled-data haptic loop (thesis chapter III).

The loop runs at its own rate T. Between samples the continuous part — manipulator and
human (eqs. 2-1 to 2-3), actuator lag, transport delay (whole plus fractional samples),
force gain and the human's voluntary motion x_hv — is integrated exactly by the matrix
exponential of the augmented system (:func:`compdesign.lti.zoh_discretize_delayed`): the
force command is held (ZOH) and delayed, and x_hv is the output of a continuous
generator that is part of the state, so it is resolved finer than T (exactly):

* ``human-noise``: x_hv is white noise, held over each sample, through a continuous
  4th-order Butterworth low-pass (band-limited random voluntary motion, the thesis's
  transparency experiment, §III "the human operator will excite the system in a random
  manner");
* ``human-sine:F``: x_hv = A·sin(2πFt) from a harmonic oscillator (an exact sinusoid);
* ``loop-noise``: band-limited white noise x_d injected at the loop break point B
  (Figure 3-2), the environment fed by x_d instead of x_m, x_hv = 0;
* ``sine:F``: a sinusoid at B, for the sine-experiment margins;
* ``force-square``: the force-tracking test of Table 3-1, a ±2 N, 0.5 Hz square-wave
  force reference with the environment disconnected.

Once per sample the digital part reads the sensors (position quantised over a range,
additive force noise, a sensor delay of whole samples), computes the environment force
F_d = Z_e·x = Ze·x[n] + Be·(x[n] − x[n−1])/T (x the sensed position, or x_d at B), runs the compensator C, and gives the
force command: u = −C(F_d) for ``open``; for ``closed`` the PI force loop
u = C_m(−C(F_d) − F_h,sensed) (eqs. 2-15, 2-18). C and C_m run as first-order DF2T
stages (CMSIS ``arm_biquad_cascade_df2T_f32`` order of operations) in float32, with the
coefficients of :mod:`compdesign.export` (``--float64`` runs the same cascade in float64).

The facts this relies on (the thesis's experiments, the exact discretisation of a delayed
input, the CMSIS order of operations) are in docs/references.md §8. Arrays are batch (trial)
first, time last.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from compdesign.errors import CompdesignError, InfeasibleError
from compdesign.lti import StateSpaceBatch, zoh_discretize, zoh_discretize_delayed
from compdesign.model.compensator import Compensator
from compdesign.model.plant import FORCE, POSITION, PlantParameters, force_input_plant, human_manipulator

if TYPE_CHECKING:
    from compdesign.export.formats import CoefficientExport
    from compdesign.measure.estimators import ModelContext
    from compdesign.model.problem import Problem
    from compdesign.optimize.stored import StoredDesign

#: the excitations; ``sine`` and ``human-sine`` take a frequency (``sine:F_HZ``)
EXCITATIONS = ("human-noise", "human-sine", "loop-noise", "sine", "force-square")
META_SCHEMA_VERSION = 1
#: band of the random voluntary motion added to experiments at B [Hz]
MOTION_BANDWIDTH_HZ = 10.0
#: the held noise's contribution to the state is formed this many samples at a time
EXO_CHUNK = 4096
#: the divergence check runs every this many samples
CHECK_EVERY = 250
#: a run stops as diverged when |x_m| exceeds this multiple of the excitation's position scale
DIVERGENCE_FACTOR = 1000.0


class DivergedError(InfeasibleError):
    """The simulated closed loop grew without bound (exit 3)."""


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class Excitation:
    """What drives the experiment.

    Attributes
    ----------
    kind : one of :data:`EXCITATIONS`
    freq_hz : sine frequency [Hz] (``sine``, ``human-sine``), square-wave frequency (``force-square``)
    amplitude : rms of the noises, peak of the sines [m]; peak force of ``force-square`` [N]
    bandwidth_hz : corner of the 4th-order Butterworth low-pass of the noises [Hz]
    motion_m : rms [m] of random voluntary motion during an experiment at B (the person does not
        hold still), band-limited like ``human-noise`` to :data:`MOTION_BANDWIDTH_HZ`; 0 by default,
        as the thesis assumes for its stability measurements
    """

    kind: str
    freq_hz: float | None = None
    amplitude: float = 0.005
    bandwidth_hz: float = 10.0
    motion_m: float = 0.0

    @property
    def motion_noise(self) -> tuple[float, float] | None:
        """(rms [m], bandwidth [Hz]) of the random voluntary motion, ``None`` without it."""
        if self.kind == "human-noise":
            return self.amplitude, self.bandwidth_hz
        if self.at_break and self.motion_m > 0:
            return self.motion_m, MOTION_BANDWIDTH_HZ
        return None

    @property
    def at_break(self) -> bool:
        """Injected at B with the loop broken there (``loop-noise``, ``sine``)."""
        return self.kind in ("loop-noise", "sine")

    @property
    def voluntary(self) -> bool:
        """Driven by the human's voluntary motion x_hv."""
        return self.kind in ("human-noise", "human-sine")

    @property
    def inject_unit(self) -> str:
        return "N" if self.kind == "force-square" else ("m" if self.at_break else "-")

    def to_dict(self) -> dict:
        out = asdict(self)
        out["inject_unit"] = self.inject_unit
        return out


def parse_excitation(
    text: str, amplitude: float | None = None, bandwidth_hz: float | None = None, motion_m: float | None = None
) -> Excitation:
    """``human-noise``, ``loop-noise``, ``sine:F_HZ``, ``human-sine:F_HZ`` or ``force-square``.

    Defaults: noises 5 mm rms band-limited to 10 Hz (human) or 200 Hz (loop), sines 5 mm
    peak, the square wave ±2 N at 0.5 Hz (Table 3-1). ``motion_m`` adds random voluntary
    motion to an experiment at B (``loop-noise``, ``sine``).
    """
    kind, _, arg = text.partition(":")
    if kind not in EXCITATIONS:
        raise CompdesignError(
            f"--excitation {text}: unknown excitation (known: human-noise, loop-noise, sine:F_HZ, "
            "human-sine:F_HZ, force-square)"
        )
    freq = None
    if kind in ("sine", "human-sine"):
        try:
            freq = float(arg)
        except ValueError:
            raise CompdesignError(f"--excitation {text}: {kind} needs a frequency, e.g. {kind}:2.5 [Hz]") from None
        if not (math.isfinite(freq) and freq > 0):
            raise CompdesignError(f"--excitation {text}: the frequency must be positive [Hz]")
    elif arg:
        raise CompdesignError(f"--excitation {text}: {kind} takes no argument")
    if kind == "force-square":
        freq = 0.5
    default_amp = 2.0 if kind == "force-square" else 0.005
    amp = default_amp if amplitude is None else float(amplitude)
    band = (200.0 if kind == "loop-noise" else 10.0) if bandwidth_hz is None else float(bandwidth_hz)
    if not (math.isfinite(amp) and amp > 0):
        raise CompdesignError(f"--amplitude {amplitude}: must be positive")
    if not (math.isfinite(band) and band > 0):
        raise CompdesignError(f"--bandwidth {bandwidth_hz}: must be positive [Hz]")
    motion = 0.0 if motion_m is None else float(motion_m)
    if not (math.isfinite(motion) and motion >= 0):
        raise CompdesignError(f"--motion {motion_m}: must be non-negative [m rms]")
    if motion > 0 and kind not in ("loop-noise", "sine"):
        raise CompdesignError(f"--motion: only for experiments at B (loop-noise, sine), not {kind}")
    return Excitation(kind, freq, amp, band, motion)


@dataclass(frozen=True)
class Sensors:
    """Sensor models, all seeded through the simulation's seed.

    Attributes
    ----------
    position_bits : quantisation of the position sensor over ``position_range_m`` (0: exact)
    position_range_m : full range of the position sensor [m], centred on 0; readings saturate
    force_noise_n : rms of the white force-sensor noise [N]
    delay_samples : whole samples by which both sensor readings lag
    """

    position_bits: int = 16
    position_range_m: float = 0.2
    force_noise_n: float = 0.02
    delay_samples: int = 0

    @classmethod
    def preset(cls, name: str) -> Sensors:
        """``default`` (16 bits over 0.2 m, 0.02 N rms, no delay) or ``off`` (ideal sensors)."""
        if name == "default":
            return cls()
        if name == "off":
            return cls(position_bits=0, force_noise_n=0.0, delay_samples=0)
        raise CompdesignError(f"--noise {name}: unknown sensor preset (known: default, off)")

    def __post_init__(self) -> None:
        if not (isinstance(self.position_bits, int) and 0 <= self.position_bits <= 52):
            raise CompdesignError(f"--position-bits {self.position_bits}: must be an integer in 0..52")
        if not (math.isfinite(self.position_range_m) and self.position_range_m > 0):
            raise CompdesignError(f"--position-range {self.position_range_m}: must be positive [m]")
        if not (math.isfinite(self.force_noise_n) and self.force_noise_n >= 0):
            raise CompdesignError(f"--force-noise {self.force_noise_n}: must be non-negative [N]")
        if not (isinstance(self.delay_samples, int) and self.delay_samples >= 0):
            raise CompdesignError(f"--sensor-delay {self.delay_samples}: must be a non-negative number of samples")

    @property
    def lsb_m(self) -> float:
        """Position quantum [m] (0: no quantisation)."""
        return self.position_range_m / 2**self.position_bits if self.position_bits else 0.0

    def to_dict(self) -> dict:
        out = asdict(self)
        out["lsb_m"] = self.lsb_m
        return out


@dataclass(frozen=True)
class DigitalController:
    """The controller as the real-time code holds it: the environment's taps, DF2T stages of C(z), the PI stage.

    Attributes
    ----------
    precision : ``float32`` or ``float64``
    sos : (S, 6) rows ``[b0, b1, b2, 1, a1, a2]`` of C(z), values exactly as run (float32 values
        for ``float32``)
    environment_taps : (2,) [b0, b1] [N/m] of F_d[n] = b0·x[n] + b1·x[n−1], Z_e(z) = Ze + Be·(1 − z⁻¹)/T
        (:func:`compdesign.export.coefficients.environment_fir`), as run
    pi_sos : (1, 6) the Tustin PI stage (eq. 2-15) as run, ``None`` for ``open``
    source : where the coefficients came from (``export`` of a design, or the compensator)
    """

    precision: str
    sos: np.ndarray
    environment_taps: np.ndarray
    pi_sos: np.ndarray | None
    source: str

    def environment(self, z: np.ndarray) -> np.ndarray:
        """Z_e(z) = b0 + b1·z⁻¹ as run [N/m]."""
        return self.environment_taps[0] + self.environment_taps[1] / z

    def to_dict(self) -> dict:
        return {
            "precision": self.precision,
            "layout": "DF2T first-order stages (CMSIS arm_biquad_cascade_df2T)",
            "sos": self.sos.tolist(),
            "environment_taps": self.environment_taps.tolist(),
            "pi_sos": None if self.pi_sos is None else self.pi_sos.tolist(),
            "source": self.source,
        }


def controller_from_compensator(
    problem: Problem, arch: str, comp: Compensator | None, precision: str = "float32", source: str = "compensator"
) -> DigitalController:
    """Tustin first-order stages of C and the PI stage, with the coefficient code of the export.

    For ``float32`` every coefficient is rounded as :mod:`compdesign.export.coefficients`
    rounds it for the CMSIS header (real roots stay real); the environment's taps and the PI stage too.
    """
    from compdesign.export import coefficients as co

    comp = comp or Compensator(1.0)
    zeros, poles, k = co.discrete_zpk(comp, problem.T, "tustin")
    sos = co.first_order_sos(zeros, poles, k)
    pi = co.pi_sos(problem.Kp, problem.Ki, problem.T) if arch == "closed" else None
    taps = co.environment_fir(problem.Ze, problem.Be, problem.T)
    if precision == "float32":
        sos = co.round_float32(sos)
        pi = None if pi is None else pi.astype(np.float32).astype(float)
        taps = taps.astype(np.float32).astype(float)
    elif precision != "float64":
        raise CompdesignError(f"precision {precision}: unknown (known: float32, float64)")
    return DigitalController(precision, sos, taps, pi, source)


def controller_from_export(export: CoefficientExport, precision: str = "float32") -> DigitalController:
    """The stages of a verified :class:`~compdesign.export.formats.CoefficientExport` (``compdesign export``).

    ``float32`` runs its ``cmsis_df2t_f32`` stages and PI stage, the C header's numbers;
    ``float64`` runs its float64 ``sos``.
    """
    from compdesign.export import coefficients as co

    closed = export.pi_sos is not None
    taps = np.asarray(export.environment_taps, float)
    if precision == "float32":
        sos = co.from_cmsis_df2t(export.cmsis_f32)
        pi = co.from_cmsis_df2t(export.pi_cmsis_f32) if closed else None  # type: ignore[arg-type]
        taps = taps.astype(np.float32).astype(float)
    else:
        sos, pi = np.asarray(export.sos, float), export.pi_sos
    return DigitalController(precision, sos, taps, pi, f"export of {export.design.source}")


# --------------------------------------------------------------------------- the plant
@dataclass(frozen=True)
class SampledPlant:
    """The augmented continuous part, exactly discretised at T.

    State ξ = [plant (4 or 5), generator (G)]. ξ[n+1] = A ξ[n] + Γ0 u[n−k] + Γ1 u[n−k−1] + B_w w[n].

    Attributes
    ----------
    a : (N, N); gamma0, gamma1, b_w : (N,)
    k : whole samples of transport delay
    c : (4, N) rows x_m [m], x_h [m], F_h [N], x_hv [m] at the sample instants
    generator_x0 : (G,) initial generator state (the oscillator of ``human-sine``)
    """

    a: np.ndarray
    gamma0: np.ndarray
    gamma1: np.ndarray
    b_w: np.ndarray
    k: int
    c: np.ndarray
    generator_x0: np.ndarray


def _generator(exc: Excitation, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Continuous generator of x_hv: (A_g, b_g, c_g, x0); empty when x_hv = 0.

    Random motion (``human-noise``, or ``motion_m`` at B): Butterworth low-pass driven by held unit
    white noise, scaled so that the stationary rms of x_hv is the target (discrete Lyapunov equation).
    ``human-sine``: ẋ = [[0, ω], [−ω, 0]] x, x0 = [0, A], x_hv = x_1 = A·sin(ωt).
    """
    if exc.kind == "human-sine":
        w = 2 * np.pi * float(exc.freq_hz or 0.0)
        return np.array([[0.0, w], [-w, 0.0]]), np.zeros(2), np.array([1.0, 0.0]), np.array([0.0, exc.amplitude])
    noise = exc.motion_noise
    if noise is None:
        return np.zeros((0, 0)), np.zeros(0), np.zeros(0), np.zeros(0)
    rms_target, bandwidth_hz = noise
    import scipy.linalg
    from scipy.signal import butter, tf2ss

    num, den = butter(4, 2 * np.pi * bandwidth_hz, analog=True)
    a, b, c, _ = tf2ss(num, den)
    d = zoh_discretize(StateSpaceBatch(a[None], b[None], c[None], np.zeros((1, 1, 1))), T)
    ad, bd = d.a[0], d.b[0]
    cov = scipy.linalg.solve_discrete_lyapunov(ad, bd @ bd.T, method="bilinear")
    rms = float(np.sqrt(c[0] @ cov @ c[0]))
    return a, b[:, 0] * (rms_target / rms), c[0], np.zeros(a.shape[0])


def sampled_plant(problem: Problem, exc: Excitation) -> SampledPlant:
    """Augment the plant (:func:`~compdesign.model.plant.force_input_plant`) with the x_hv generator and
    discretise it exactly: ZOH and the (fractional) transport delay on the command, the generator's held
    noise on its own input."""
    params = PlantParameters.from_problems([problem])
    plant = force_input_plant(params)
    hm = human_manipulator(params)
    n_p = plant.order
    b_hv = np.zeros(n_p)
    b_hv[:4] = hm.b[0, :, 1]  # X_hv enters the human-manipulator states; the actuator state does not see it
    d_hv = hm.d[0, :, 1]  # feedthrough of X_hv to [F_h, X_m] (the change of state in plant.human_manipulator)
    a_g, b_g, c_g, x0 = _generator(exc, problem.T)
    n_g = a_g.shape[0]
    n = n_p + n_g
    a = np.zeros((n, n))
    a[:n_p, :n_p] = plant.a[0]
    a[:n_p, n_p:] = np.outer(b_hv, c_g)
    a[n_p:, n_p:] = a_g
    b_u = np.zeros((n, 1))
    b_u[:n_p, 0] = plant.b[0, :, 0]
    b_w = np.zeros((n, 1))
    b_w[n_p:, 0] = b_g
    c = np.zeros((4, n))
    c[0, :n_p] = plant.c[0, POSITION]
    c[1, 2] = 1.0  # x_h, the arm position (plant.human_manipulator's state 2)
    c[2, :n_p] = plant.c[0, FORCE]
    c[2, n_p:] = d_hv[FORCE] * c_g
    c[3, n_p:] = c_g
    zero_d = np.zeros((1, 4, 1))
    sys_u = StateSpaceBatch(a[None], b_u[None], c[None], zero_d)
    disc, k = zoh_discretize_delayed(sys_u, problem.T, np.asarray(params.delay_s, float))
    bw = zoh_discretize(StateSpaceBatch(a[None], b_w[None], c[None], zero_d), problem.T).b[0, :, 0]
    return SampledPlant(disc.a[0], disc.b[0, :, 0], disc.b[0, :, 1], bw, int(k[0]), c, x0)


# --------------------------------------------------------------------------- the run
@dataclass(frozen=True)
class Simulation:
    """One simulated experiment: the logs of every trial and what made them.

    Attributes
    ----------
    t_s : (N,) sample instants [s]
    signals : column name → (trials, N) array: the log columns (:data:`compdesign.measure.logs.SCHEMA`) but ``t_s``
    meta : the ``simulation.json`` object without provenance
    """

    t_s: np.ndarray
    signals: dict
    meta: dict = field(default_factory=dict)

    @property
    def trials(self) -> int:
        return self.signals["x_m_m"].shape[0]

    def trial_columns(self, i: int) -> dict:
        """The log of trial ``i``: column → (N,) float64."""
        return {"t_s": self.t_s, **{k: v[i] for k, v in self.signals.items()}}


def simulate(
    problem: Problem,
    arch: str,
    controller: DigitalController,
    excitation: Excitation,
    sensors: Sensors,
    duration_s: float,
    trials: int = 1,
    seed: int = 0,
    freq_hz: np.ndarray | None = None,
    progress: Callable[[float], None] | None = None,
    start: str = "steady",
) -> Simulation:
    """Run ``trials`` independent trials of ``duration_s`` at the loop's period T, vectorised over trials.

    Parameters
    ----------
    problem : the problem (plant, Z_e, PI gains, T)
    arch : ``open`` or ``closed``
    controller : the digital compensator, Z_e and PI as run (:func:`controller_from_compensator`)
    excitation, sensors : see :class:`Excitation`, :class:`Sensors`
    duration_s : length of each trial [s]
    trials : number of trials B; each gets its own noise streams from ``seed``
    freq_hz : (B,) optional, one sine frequency per trial (``sine`` only): batched sine experiments
    progress : optional callable(done_fraction)
    start : ``steady`` (default): a sinusoidal experiment (``sine``, ``human-sine``) starts in its
        periodic steady state (:func:`steady_start`); ``rest``: every experiment starts at rest

    Returns
    -------
    Simulation, each signal (B, N)

    Raises
    ------
    DivergedError
        when |x_m| exceeds :data:`DIVERGENCE_FACTOR` × the excitation's position scale (checked every
        :data:`CHECK_EVERY` samples): the run stops there.
    """
    if arch not in ("open", "closed"):
        raise CompdesignError(f"--arch {arch}: unknown architecture (known: open, closed)")
    if (controller.pi_sos is not None) != (arch == "closed"):
        raise CompdesignError(f"the controller's PI stage does not match --arch {arch}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise CompdesignError(f"--duration {duration_s}: must be positive [s]")
    if trials < 1:
        raise CompdesignError(f"--trials {trials}: need at least one")
    T = problem.T
    n_steps = int(round(duration_s / T))
    if n_steps < 2:
        raise CompdesignError(f"--duration {duration_s}: shorter than two samples (T = {T} s)")
    freqs = np.atleast_1d(np.asarray(freq_hz if freq_hz is not None else (excitation.freq_hz or 0.0), float))
    if excitation.kind in ("sine", "human-sine") and not np.all((freqs > 0) & (freqs < 0.5 / T)):
        raise CompdesignError(
            f"--excitation {excitation.kind}: the frequency must lie in (0, {0.5 / T:g}) Hz, below Nyquist"
        )
    plant = sampled_plant(problem, excitation)
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(trials)]
    t = np.arange(n_steps) * T
    inject = _injection(excitation, t, streams, T, freq_hz)
    w = np.stack([s.standard_normal(n_steps) for s in streams]) if excitation.motion_noise else None
    dtype = np.float32 if controller.precision == "float32" else np.float64
    force_noise = (
        np.stack([s.standard_normal(n_steps) for s in streams]) * sensors.force_noise_n
        if sensors.force_noise_n > 0
        else np.zeros((trials, n_steps))
    )
    if start not in ("steady", "rest"):
        raise CompdesignError(f"--start {start}: unknown (known: steady, rest)")
    steady = None
    if start == "steady" and excitation.kind in ("sine", "human-sine"):
        steady = steady_start(plant, controller, excitation, sensors, np.broadcast_to(freqs, (trials,)), T)
    outs, u = _run(
        plant,
        controller,
        excitation,
        sensors,
        inject,
        w,
        force_noise.astype(dtype),
        dtype,
        _position_limit(excitation, problem),
        T,
        progress,
        steady,
    )
    # the sensed signals again, vectorised, with the loop's own operations: bitwise what the loop used
    ks, n = sensors.delay_samples, n_steps
    x_read, f_read = outs[0][:, :n], outs[1][:, :n]  # sample i reads the outputs of sample i − k_s
    x_h, x_hv = outs[2][:, ks:], outs[3][:, ks:]
    x_meas = _quantise(x_read, sensors).astype(dtype)
    f_meas = f_read.astype(dtype) + force_noise.astype(dtype)
    if excitation.at_break:
        env_in = inject.astype(dtype)
    elif excitation.voluntary:
        env_in = x_meas
    else:
        env_in = np.zeros_like(x_meas)
    b0, b1 = (np.asarray(v, dtype) for v in controller.environment_taps)
    f_d = np.multiply(env_in, b0)
    if b1 != 0:  # the loop's order of operations: b0·x[n] + b1·x[n−1]
        first = np.zeros(trials) if steady is None else steady.x_in_prev.real
        prev = np.concatenate([first.astype(dtype)[:, None], env_in[:, :-1]], axis=1)
        f_d = np.add(f_d, np.multiply(prev, b1))
    signals = {
        "x_m_m": x_meas.astype(float),
        "x_h_m": x_h,
        "f_h_n": f_meas.astype(float),
        "f_d_n": f_d.astype(float),
        "u_n": u.astype(float),
        "x_hv_m": x_hv,
        "inject": inject,
    }
    meta: dict[str, Any] = {
        "start": "steady" if steady is not None else "rest",
        "sample_period_s": T,
        "samples": n_steps,
        "duration_s": n_steps * T,
        "trials": trials,
        "seed": seed,
        "excitation": excitation.to_dict(),
        "sensors": sensors.to_dict(),
        "controller": controller.to_dict(),
        "transport_delay_samples": plant.k,
    }
    if freq_hz is not None:
        meta["excitation"]["freq_hz_per_trial"] = [float(f) for f in np.atleast_1d(freq_hz)]
    return Simulation(t, signals, meta)


def _injection(
    exc: Excitation, t: np.ndarray, streams: list[np.random.Generator], T: float, freq_hz: np.ndarray | None
) -> np.ndarray:
    """The signal at B [m] (``loop-noise``, ``sine``) or the force reference [N] (``force-square``): (B, N)."""
    b = len(streams)
    if exc.kind == "sine":
        f = np.broadcast_to(np.asarray(exc.freq_hz if freq_hz is None else freq_hz, float), (b,))
        return exc.amplitude * np.sin(2 * np.pi * f[:, None] * t[None, :])
    if freq_hz is not None:
        raise CompdesignError("one frequency per trial needs the sine excitation")
    if exc.kind == "force-square":
        return exc.amplitude * np.where(np.sin(2 * np.pi * float(exc.freq_hz or 0.0) * t + 1e-12) >= 0, 1.0, -1.0)[
            None
        ].repeat(b, 0)
    if exc.kind == "loop-noise":
        from scipy.signal import butter, sosfilt

        if exc.bandwidth_hz >= 0.5 / T:
            raise CompdesignError(f"--bandwidth {exc.bandwidth_hz}: must be below Nyquist ({0.5 / T:g} Hz)")
        sos = butter(4, exc.bandwidth_hz, fs=1 / T, output="sos")
        white = np.stack([s.standard_normal(t.size) for s in streams])
        impulse = sosfilt(sos, np.r_[1.0, np.zeros(int(20 / (exc.bandwidth_hz * T)) + 1000)])
        return sosfilt(sos, white, axis=-1) * (exc.amplitude / np.sqrt(np.sum(impulse**2)))
    return np.zeros((b, t.size))


def _position_limit(exc: Excitation, problem: Problem) -> float:
    """|x_m| beyond which a run counts as diverged [m]."""
    scale = exc.amplitude / problem.Ze if exc.kind == "force-square" else exc.amplitude
    return DIVERGENCE_FACTOR * max(scale, 1e-6)


def _quantise(x: np.ndarray, sensors: Sensors) -> np.ndarray:
    """Mid-tread quantisation to the sensor's quantum [m] (the range sets the quantum; no saturation)."""
    lsb = sensors.lsb_m
    if lsb == 0:
        return x
    return np.rint(x * (1.0 / lsb)) * lsb


@dataclass(frozen=True)
class SteadyStart:
    """The sinusoidal steady state at sample 0, per trial: every state of the loop as a phasor.

    A real signal s[n] is Re(S·z^n), z = e^{jωT}. Attributes: ``z`` (B,); ``xi`` (B, n) the augmented
    plant state; ``u`` (B,) the command; ``outputs`` (B, 4) x_m, F_h, x_h, x_hv; ``d1``, ``d2``
    (S, B) the compensator's DF2T states; ``pd`` (B,) the PI stage's state; ``x_in_prev`` (B,) the
    environment's input one sample back (its damper's state).
    """

    z: np.ndarray
    xi: np.ndarray
    u: np.ndarray
    outputs: np.ndarray
    d1: np.ndarray
    d2: np.ndarray
    pd: np.ndarray
    x_in_prev: np.ndarray


def _stage_response(sos: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(b0 + b1 z⁻¹ + b2 z⁻²)/(1 + a1 z⁻¹ + a2 z⁻²) of each row: (S, B)."""
    zi = 1 / z[None, :]
    return (sos[:, :1] + sos[:, 1:2] * zi + sos[:, 2:3] * zi**2) / (1 + sos[:, 4:5] * zi + sos[:, 5:6] * zi**2)


def steady_start(
    plant: SampledPlant, ctl: DigitalController, exc: Excitation, sensors: Sensors, freq_hz: np.ndarray, T: float
) -> SteadyStart:
    """The periodic steady state of a sinusoidal experiment (``sine`` at B or ``human-sine``).

    The loop is linear (exactly so at float64 without quantisation), so at z = e^{jωT} the plant
    phasor Ξ and the command U solve (zI − Φ)Ξ − Γ(z)U = (generator) and U = K·y + k0: the digital
    part K from the sensed [F_h, x_m] (sensor delay z^{−k_s}) and, at B, the injected phasor; Γ(z) =
    Γ0 z^{−k} + Γ1 z^{−k−1}. C and C_m are the stages as run, and each DF2T state follows from its
    stage's input and output phasors. Starting there, the logged signals are the steady state from
    the first sample: no transient of the human's slow arm mode (21 s on phi) to wait for.
    """
    n = plant.a.shape[0]
    n_g = plant.generator_x0.size
    n_p = n - n_g
    w = 2 * np.pi * np.asarray(freq_hz, float)
    z = np.exp(1j * w * T)
    b = z.size
    amp = exc.amplitude
    gen = np.zeros((b, n_g), complex)
    if exc.kind == "human-sine":
        gen[:, 0], gen[:, 1] = -1j * amp, amp  # x_g = [A·sin, A·cos]
    d = np.full(b, -1j * amp) if exc.at_break else np.zeros(b, complex)  # A·sin(ωnT) at B
    c_all = plant.c  # x_m, x_h, F_h, x_hv
    comp = np.prod(_stage_response(ctl.sos, z), axis=0)
    cm = _stage_response(ctl.pi_sos, z)[0] if ctl.pi_sos is not None else None
    ze = ctl.environment(z)
    sense = z**-sensors.delay_samples
    env = exc.voluntary
    k_x = -comp * ze * sense if env else np.zeros(b, complex)
    k_0 = -comp * ze * d
    k_f = np.zeros(b, complex)
    if cm is not None:
        k_x, k_0, k_f = cm * k_x, cm * k_0, -cm * sense
    xi = np.zeros((b, n), complex)
    u = np.zeros(b, complex)
    a11, a12 = plant.a[:n_p, :n_p], plant.a[:n_p, n_p:]
    for i in range(b):
        gam = (plant.gamma0 * z[i] ** -plant.k + plant.gamma1 * z[i] ** (-plant.k - 1))[:n_p]
        lhs = np.zeros((n_p + 1, n_p + 1), complex)
        lhs[:n_p, :n_p] = z[i] * np.eye(n_p) - a11
        lhs[:n_p, n_p] = -gam
        lhs[n_p, :n_p] = -(k_x[i] * c_all[0, :n_p] + k_f[i] * c_all[2, :n_p])
        lhs[n_p, n_p] = 1.0
        rhs = np.zeros(n_p + 1, complex)
        rhs[:n_p] = a12 @ gen[i]
        rhs[n_p] = k_0[i] + (k_x[i] * c_all[0, n_p:] + k_f[i] * c_all[2, n_p:]) @ gen[i]
        sol = np.linalg.solve(lhs, rhs)
        xi[i, :n_p], xi[i, n_p:], u[i] = sol[:n_p], gen[i], sol[n_p]
    y = xi @ c_all.T  # (B, 4): x_m, x_h, F_h, x_hv
    outputs = y[:, [0, 2, 1, 3]]
    env_in = sense * y[:, 0] if env else d  # what the environment reads
    x_in = ze * env_in
    d1 = np.zeros((len(ctl.sos), b), complex)
    d2 = np.zeros_like(d1)
    for j, row in enumerate(ctl.sos):
        out = _stage_response(row[None, :], z)[0] * x_in
        d1[j] = out - row[0] * x_in
        d2[j] = (row[2] * x_in - row[5] * out) / z
        x_in = out
    pd = np.zeros(b, complex)
    if ctl.pi_sos is not None:
        e = -x_in - sense * y[:, 2]
        pd = u - ctl.pi_sos[0, 0] * e
    return SteadyStart(z, xi, u, outputs, d1, d2, pd, env_in / z)


def _run(
    plant: SampledPlant,
    ctl: DigitalController,
    exc: Excitation,
    sensors: Sensors,
    inject: np.ndarray,
    w: np.ndarray | None,
    force_noise: np.ndarray,
    dtype: type[np.floating],
    limit: float,
    T: float,
    progress: Callable[[float], None] | None,
    start: SteadyStart | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The per-sample loop, from rest or from the steady state ``start``.

    Returns the true outputs x_m, F_h (what the sensors read), x_h and x_hv, (4, B, k_s + N), the first
    k_s samples the sensors' past (zero from rest), and the commands u (B, N).

    The state row is [ξ (n), u-history (k + 2), x_m, F_h, x_h, x_hv]: one matrix product advances the
    plant, shifts the command delay line and forms the next outputs, so each sample costs one product
    and the controller's stage arithmetic. Only the four outputs are kept per sample. The sensed values
    are recomputed afterwards from them with the same operations (bitwise the values the loop used).
    """
    b, n_steps = inject.shape
    n = plant.a.shape[0]
    k = plant.k
    h0 = n  # column of u[n]; u[n − j] at h0 + j
    nh = k + 2
    cx = n + nh  # the outputs x_m, F_h, x_h, x_hv: the last four columns
    width = n + nh + 4
    m = np.zeros((width, width))  # row vector convention: row' = row @ m
    ax = np.zeros((width, n))
    ax[:n, :] = plant.a.T
    ax[h0 + k, :] = plant.gamma0
    ax[h0 + k + 1, :] = plant.gamma1
    m[:, :n] = ax
    for j in range(1, nh):
        m[h0 + j - 1, h0 + j] = 1.0
    out_rows = plant.c[[0, 2, 1, 3]]  # (4, n): x_m, F_h, x_h, x_hv
    m[:, cx:] = ax @ out_rows.T
    row = np.zeros((b, width))
    row[:, n - plant.generator_x0.size : n] = plant.generator_x0
    if start is not None:
        row[:, :n] = start.xi.real
        for j in range(1, nh):  # u[−j]
            row[:, h0 + j] = (start.u * start.z**-j).real
    row[:, cx:] = row[:, :n] @ out_rows.T
    bw = None
    if w is not None:
        bw = np.zeros(width)
        bw[:n] = plant.b_w
        bw[cx:] = out_rows @ plant.b_w
    w_t = None if w is None else np.ascontiguousarray(w.T)
    exo = np.zeros((0, b, width))
    ks = sensors.delay_samples
    # outputs [ks + i] are those at sample i; the first ks rows are the sensors' zero past
    hist = np.zeros((n_steps + ks, b, 4))
    if start is not None:
        for j in range(1, ks + 1):  # the sensors' past in the steady state
            hist[ks - j] = (start.outputs * start.z[:, None] ** -j).real
    nxt = np.empty_like(row)
    u_log = np.empty((n_steps, b), dtype)
    lsb = sensors.lsb_m
    inv_lsb = 1.0 / lsb if lsb else 0.0

    def coeff(v: float) -> np.ndarray:  # broadcast to the batch: array-array ufuncs are the fastest path
        return np.full(b, v, dtype)

    stages = [(coeff(r[0]), coeff(r[1]), coeff(r[2]), coeff(-r[4]), coeff(-r[5])) for r in ctl.sos]
    biquad = any(r[2] != 0 or r[5] != 0 for r in ctl.sos)
    pi = None if ctl.pi_sos is None else (coeff(ctl.pi_sos[0, 0]), coeff(ctl.pi_sos[0, 1]), coeff(-ctl.pi_sos[0, 4]))
    e0, e1 = coeff(ctl.environment_taps[0]), coeff(ctl.environment_taps[1])
    damper = ctl.environment_taps[1] != 0
    x_prev = np.zeros(b, dtype) if start is None else start.x_in_prev.real.astype(dtype)
    d1 = [np.zeros(b, dtype) for _ in stages]
    d2 = [np.zeros(b, dtype) for _ in stages]
    pd = np.zeros(b, dtype)
    if start is not None:
        d1 = [start.d1[j].real.astype(dtype) for j in range(len(stages))]
        d2 = [start.d2[j].real.astype(dtype) for j in range(len(stages))]
        pd = start.pd.real.astype(dtype)
    y, tmp, acc, e, u = (np.zeros(b, dtype) for _ in range(5))
    inj = np.ascontiguousarray(inject.T.astype(dtype))
    fnoise = np.ascontiguousarray(force_noise.T)
    mode = "break" if exc.at_break else ("env" if exc.voluntary else "force")
    quantise = mode == "env" and lsb > 0
    cnt = np.empty(b)
    dot, rint, mul, add, sub = np.dot, np.rint, np.multiply, np.add, np.subtract
    for i in range(n_steps):
        now = row
        hist[i + ks] = now[:, cx:]
        read = hist[i]
        if mode == "force":
            acc[:] = inj[i]
        else:
            if mode == "break":
                x = inj[i]
            elif quantise:
                mul(read[:, 0], inv_lsb, out=cnt)
                rint(cnt, out=cnt)
                cnt *= lsb
                x = cnt.astype(dtype)
            else:
                x = read[:, 0].astype(dtype)
            mul(e0, x, out=acc)  # the environment: F_d = b0·x[n] + b1·x[n−1]
            if damper:
                mul(e1, x_prev, out=tmp)
                add(acc, tmp, out=acc)
                x_prev[:] = x
            for j, (b0, b1, b2, a1, a2) in enumerate(stages):  # CMSIS df2T order of operations
                mul(b0, acc, out=y)
                add(y, d1[j], out=y)
                mul(b1, acc, out=tmp)
                if biquad:
                    add(tmp, d2[j], out=tmp)
                    mul(a1, y, out=d1[j])
                    add(tmp, d1[j], out=d1[j])
                    mul(b2, acc, out=tmp)
                    mul(a2, y, out=d2[j])
                    add(tmp, d2[j], out=d2[j])
                else:  # first-order stage: b2 = a2 = 0, so d2 stays exactly 0
                    mul(a1, y, out=d1[j])
                    add(tmp, d1[j], out=d1[j])
                acc, y = y, acc
            np.negative(acc, out=acc)
        if pi is None:
            u[:] = acc
        else:
            add(read[:, 1].astype(dtype), fnoise[i], out=e)
            sub(acc, e, out=e)
            mul(pi[0], e, out=u)
            add(u, pd, out=u)
            mul(pi[1], e, out=tmp)
            mul(pi[2], u, out=pd)
            add(tmp, pd, out=pd)
        u_log[i] = u
        now[:, h0] = u
        dot(now, m, out=nxt)
        if bw is not None and w_t is not None:
            j = i % EXO_CHUNK
            if j == 0:  # the held noise's contribution, a chunk of samples at a time
                exo = w_t[i : i + EXO_CHUNK, :, None] * bw
            nxt += exo[j]
        row, nxt = nxt, row
        if i % CHECK_EVERY == 0:
            peak = float(np.max(np.abs(row[:, cx])))
            if not peak <= limit:
                raise DivergedError(
                    f"the simulated loop diverged at t = {i * T:.3f} s (|x_m| = {peak:.3g} m > {limit:.3g} m): "
                    "the closed loop is unstable; stopped, no logs written"
                )
            if progress is not None:
                progress(i / n_steps)
    return np.ascontiguousarray(hist.transpose(2, 1, 0)), u_log.T.copy()


# --------------------------------------------------------------------------- experiments
def controller_for(
    problem: Problem,
    arch: str,
    compensator: Compensator | None,
    design: StoredDesign | None = None,
    precision: str = "float32",
) -> DigitalController:
    """The digital part a simulation runs.

    With ``design`` (a :class:`~compdesign.optimize.stored.StoredDesign`), the realisation that
    ``compdesign export`` verifies and writes (:func:`compdesign.export.formats.realise`: exit 3 if it
    refuses): its C(z) stages, Z_e and PI stage, as the C header holds them. Otherwise ``compensator``
    (``None``: C = 1) through the same coefficient code, unverified.
    """
    if design is None:
        return controller_from_compensator(problem, arch, compensator, precision)
    from compdesign.export.formats import realise

    if design.spec.arch != arch:
        raise CompdesignError(f"--design {design.source}: designed for --arch {design.spec.arch}, not {arch}")
    if design.problem.T != problem.T:
        raise CompdesignError(
            f"--design {design.source}: designed for T = {design.problem.T} s, the problem samples at {problem.T} s"
        )
    return controller_from_export(realise(design), precision)


def experiment_meta(
    problem: Problem,
    arch: str,
    axis: str,
    compensator: Compensator | None,
    design: StoredDesign | None,
    sim: Simulation,
) -> dict:
    """The ``simulation.json`` object: the problem echo and hash, the design, excitation, sensors, seed
    and provenance."""
    from compdesign._util import provenance

    design_info = None
    if design is not None:
        from compdesign.optimize.result import result_hash

        design_info = {
            "file": Path(design.source.split(" ", 1)[-1]).name,
            "result_hash": result_hash(design.data),
            "problem_hash": design.problem.hash,
        }
    comp = design.compensator if design is not None else compensator
    return {
        "format": "compdesign-simulation",
        "schema_version": META_SCHEMA_VERSION,
        "axis": axis,
        "arch": arch,
        "problem": {"name": problem.name, "hash": problem.hash, "echo": problem.to_dict()},
        "compensator": None if comp is None else comp.to_dict(),
        "design": design_info,
        **sim.meta,
        "provenance": provenance(),
    }


def model_context_from_meta(meta: dict, source: str) -> ModelContext:
    """Problem, architecture and compensator of a ``simulation.json``: a
    :class:`~compdesign.measure.estimators.ModelContext`. The problem echo must match its hash."""
    from compdesign.measure.estimators import ModelContext
    from compdesign.model.problem import from_dict

    try:
        block, arch = meta["problem"], meta["arch"]
        problem = from_dict(block["echo"], f"{source}: problem", str(block.get("name", "problem")))
        if problem.hash != block["hash"]:
            raise CompdesignError(f"{source}: the problem echo does not match its hash (edited?)")
        comp = meta.get("compensator")
        compensator = (
            None
            if comp is None
            else Compensator.from_values(comp["gain"], comp["zeros"], comp["poles"], f"{source}: compensator")
        )
    except (KeyError, TypeError) as exc:
        raise CompdesignError(f"{source}: not a simulation.json of compdesign simulate (missing {exc})") from None
    if arch not in ("open", "closed"):
        raise CompdesignError(f"{source}: arch {arch!r} is not open or closed")
    return ModelContext(problem, arch, compensator, "none" if compensator is None else compensator.zpk_string())
