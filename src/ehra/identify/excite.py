"""Excitation signals for identification, limited to what the rig can do.

Kinds (all zero-mean shapes of unit peak, scaled by one amplitude ``A``):

* ``multisine``: equal-amplitude cosines at every multiple of ``1/period`` in the band
  ``[f_min, f_max]``, Schroeder phases ``phi_k = -pi k (k - 1) / K`` then a few clipping
  iterations (clip at 90 % of the peak, keep the new phases, restore the amplitudes) that
  lower the crest factor further; the lowest crest factor found is kept;
* ``prbs``: a maximum-length binary sequence (``scipy.signal.max_len_seq``) with bit
  time ``1 / (2 f_max)``;
* ``chirp``: a logarithmic sweep from ``f_min`` to ``f_max``;
* ``steps``: random levels in ``[-1, 1]`` held ``hold`` seconds.

PRBS and steps switch through a raised-cosine (Hann) transition of ``ramp`` seconds
(default ``1/(4 f_max)``), so that the angle has finite speed and acceleration.

Targets. ``reference`` (default): the signal is an *angle reference* about the centre
of the stroke, for the rig's own position controller (closed loop; what keeps the rig
safe with a load). ``pump``: the signal is an open-loop *pump speed command*.

Amplitude limit (``limits``). With the unit shape ``s(t)`` and its derivatives (central
differences on the output grid), the angle ``theta = theta_c + A s`` (reference) or, for
``pump``, ``A`` times the angle and pressure difference of the design model driven by
``s`` from rest at 0 rad without load (hydraulic mode included) must satisfy

* stroke: ``max |theta - theta_c| <= stroke_fraction (theta_max - theta_min) / 2``;
* pump speed: the flow ``D_a |theta'|`` needs ``|w| = D_a |theta'| / D_p <= speed_fraction w_max``
  (for ``pump``: ``A <= speed_fraction w_max``);
* pressure: ``|J theta'' + B theta'| + |T_L| <= D_a pressure_fraction p_max`` with
  ``p_max`` the lower of the relief cracking pressure and the sensor full scale minus
  the charge pressure (reference: the rigid-body torque that accelerates the load and
  holds it, leakage and friction besides B and the oil's compliance neglected, so the
  closed loop's own pressure peaks are not in it; pump: ``D_a |dp|`` of the design
  model's response instead of the rigid-body torque).

The open-loop pump command ignores the holding flow the leakage takes under a load: the
angle drifts by about ``C_il T_L / (D_a^2)`` rad/s (0.08 rad/s on ``ehra-rig-v1``), so
``pump`` is for short records or an unloaded rig.

The amplitude is the smallest of the three (or the given one, an error if larger).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

__all__ = ["ExciteSpec", "Excitation", "excite", "KINDS", "MAX_SYNTHESIS"]

KINDS = ("multisine", "prbs", "chirp", "steps")


@dataclass(frozen=True)
class ExciteSpec:
    """Settings of an excitation (units: s, Hz, rad or rad/s)."""

    kind: str = "multisine"
    target: str = "reference"
    duration: float = 20.0
    f_min: float = 0.2
    f_max: float = 10.0
    period: float | None = None
    hold: float = 0.5
    ramp: float | None = None
    amplitude: float | None = None
    stroke_fraction: float = 0.5
    speed_fraction: float = 0.6
    pressure_fraction: float = 0.6
    lead_in: float = 1.0
    seed: int = 0
    sample_time: float | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError(f"--kind {self.kind!r}: expected one of {list(KINDS)}")
        if self.target not in ("reference", "pump"):
            raise ConfigError(f"--target {self.target!r}: expected 'reference' or 'pump'")
        for name in ("duration", "f_min", "f_max", "hold", "period", "ramp", "amplitude", "sample_time"):
            v = getattr(self, name)
            if v is None and name in ("period", "ramp", "amplitude", "sample_time"):
                continue
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0):
                what = (" (the signal's sign is its shape's: a negative amplitude is the same excitation, "
                        "inverted)" if name == "amplitude" else "")
                raise ConfigError(f"--{name.replace('_', '-')} {v!r}: expected a positive finite number{what}")
        if self.f_min >= self.f_max:
            raise ConfigError(f"--f-min {self.f_min:g} Hz >= --f-max {self.f_max:g} Hz: expected f_min < f_max")
        for name in ("stroke_fraction", "speed_fraction", "pressure_fraction"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v <= 1):
                raise ConfigError(f"--{name.replace('_', '-')} {v!r}: expected a fraction in (0, 1]")
        if not (isinstance(self.lead_in, (int, float)) and 0 <= self.lead_in < self.duration):
            raise ConfigError(f"--lead-in {self.lead_in!r} s: expected 0 <= lead-in < duration ({self.duration:g} s)")
        if self.period is not None and self.period > self.duration - self.lead_in + 1e-12:
            raise ConfigError(f"--period {self.period!r} s: expected at most the duration minus the lead-in "
                              f"({self.duration - self.lead_in:g} s)")
        if not (isinstance(self.seed, (int, np.integer)) and not isinstance(self.seed, bool)
                and 0 <= self.seed < 2**63):
            raise ConfigError(f"--seed {self.seed!r}: expected an integer in [0, 2^63)")

    def check_grid(self, dt: float, substeps: int = 1, allow_large: bool = False) -> int:
        """Check the settings against the sample time ``dt`` [s] and return the number of
        samples: ``f_max`` at most the Nyquist frequency ``1/(2 dt)``, ``hold`` and the
        ramp at least one sample, the record within the cost guard (:mod:`ehra._guard`,
        as the closed-loop run of ``run.toml``; ``substeps`` its integrator substeps),
        and a multisine's synthesis (frequencies x samples) at most
        :data:`MAX_SYNTHESIS`."""
        from .._guard import check_cost

        nyquist = 0.5 / dt
        if self.f_max > nyquist * (1 + 1e-12):
            raise ConfigError(f"--f-max {self.f_max:g} Hz is above the Nyquist frequency {nyquist:g} Hz of the "
                              f"sample time {dt:g} s: expected at most {nyquist:g} Hz")
        for name in ("hold", "ramp"):
            v = getattr(self, name)
            if v is not None and v < dt * (1 - 1e-12):
                raise ConfigError(f"--{name} {v!r} s is shorter than the sample time {dt:g} s: expected at least that")
        n = int(round(self.duration / dt)) + 1
        check_cost(n, substeps, allow_large=allow_large)
        if self.kind == "multisine":
            period = self.period or (self.duration - self.lead_in)
            work = float(np.floor(self.f_max * period)) * n
            if work > MAX_SYNTHESIS and not allow_large:
                raise ConfigError(
                    f"a multisine of about {self.f_max * period:.3g} frequencies over {n} samples ({work:.3g} cosine "
                    f"evaluations) exceeds the limit {MAX_SYNTHESIS:.3g}: lower --f-max or shorten --duration/--period")
        return n


#: most cosine evaluations (frequencies x samples) of one multisine (about 10 s of one core)
MAX_SYNTHESIS = 1e9


@dataclass
class Excitation:
    """An excitation: ``t`` [s], ``value`` (angle reference [rad] or pump command
    [rad/s]), and what limited it."""

    spec: ExciteSpec
    t: np.ndarray
    value: np.ndarray
    amplitude: float
    limits: dict
    crest_factor: float
    frequencies: list

    @property
    def column(self) -> str:
        return "reference" if self.spec.target == "reference" else "pump_speed"

    @property
    def unit(self) -> str:
        return "rad" if self.spec.target == "reference" else "rad/s"

    def summary(self) -> dict:
        return {"spec": dataclasses.asdict(self.spec), "amplitude": self.amplitude, "unit": self.unit,
                "limits": self.limits, "crest_factor": self.crest_factor, "samples": int(self.t.shape[0]),
                "frequencies_hz": self.frequencies[:200], "n_frequencies": len(self.frequencies)}


def _crest(x):
    return float(np.max(np.abs(x)) / np.sqrt(np.mean(x ** 2)))


def _multisine(t, spec, period):
    k = np.arange(1, int(np.floor(spec.f_max * period)) + 1)
    f = k / period
    f = f[(f >= spec.f_min - 1e-12) & (f <= spec.f_max + 1e-12)]
    if f.size == 0:
        raise ConfigError(f"no multiple of 1/period = {1 / period:g} Hz lies in [{spec.f_min:g}, {spec.f_max:g}] Hz: "
                          "expected a longer period or a wider band")
    K = f.size
    phases = -np.pi * np.arange(1, K + 1) * np.arange(0, K) / K
    # one period on a fine grid for the crest-factor iterations
    n = max(int(round(period / (t[1] - t[0]))), 4 * int(f[-1] * period) + 4)
    tp = np.arange(n) * period / n
    idx = np.rint(f * period).astype(int)

    def synth(ph):
        spec_ = np.zeros(n // 2 + 1, complex)
        spec_[idx] = np.exp(1j * ph)
        return np.fft.irfft(spec_, n)

    best, best_cf = phases, _crest(synth(phases))
    ph = phases
    for _ in range(60):
        x = synth(ph)
        c = 0.9 * np.max(np.abs(x))
        ph = np.angle(np.fft.rfft(np.clip(x, -c, c))[idx])
        cf = _crest(synth(ph))
        if cf < best_cf:
            best, best_cf = ph, cf
    x = np.zeros_like(t)
    for fk, pk in zip(f, best):
        x += np.cos(2 * np.pi * fk * t + pk)
    return x, f.tolist()


def _smooth_switch(levels_t, levels, t, ramp):
    """Piecewise-constant ``levels`` switching at ``levels_t``, with Hann transitions."""
    x = np.full_like(t, levels[0])
    for tk, a, b in zip(levels_t[1:], levels[:-1], levels[1:]):
        s = np.clip((t - tk) / ramp, 0.0, 1.0)
        x += (b - a) * 0.5 * (1 - np.cos(np.pi * s))
    return x


def _shape(t, spec):
    rng = np.random.default_rng(spec.seed)
    period = spec.period or (spec.duration - spec.lead_in)
    ramp = spec.ramp or 1.0 / (4.0 * spec.f_max)
    tt = t - spec.lead_in
    if spec.kind == "multisine":
        x, freqs = _multisine(tt, spec, period)
    elif spec.kind == "chirp":
        T = spec.duration - spec.lead_in
        k = np.log(spec.f_max / spec.f_min) / T
        x = np.sin(2 * np.pi * spec.f_min * (np.exp(k * np.clip(tt, 0, None)) - 1) / k)
        freqs = [spec.f_min, spec.f_max]
    elif spec.kind == "prbs":
        from scipy.signal import max_len_seq

        tb = 1.0 / (2.0 * spec.f_max)
        nbits = int(np.ceil((spec.duration - spec.lead_in) / tb)) + 1
        order = max(3, int(np.ceil(np.log2(nbits + 1))))
        seq = max_len_seq(order, length=nbits)[0] * 2.0 - 1.0
        x = _smooth_switch(np.arange(nbits) * tb, seq, tt, ramp)
        freqs = [1.0 / ((2 ** order - 1) * tb), 1.0 / (2 * tb)]
    else:  # steps
        nlev = int(np.ceil((spec.duration - spec.lead_in) / spec.hold)) + 1
        levels = rng.uniform(-1, 1, nlev)
        x = _smooth_switch(np.arange(nlev) * spec.hold, levels, tt, ramp)
        freqs = [1.0 / spec.hold]
    # lead-in: rest, then a Hann fade-in over the lead-in's last half (no jump at the start)
    fade = np.clip((t - 0.5 * spec.lead_in) / max(0.5 * spec.lead_in, 1e-12), 0, 1) if spec.lead_in > 0 else 1.0
    x = x * (0.5 * (1 - np.cos(np.pi * fade)) if spec.lead_in > 0 else 1.0)
    x = x - (x[t >= spec.lead_in].mean() if spec.kind != "multisine" else 0.0) * (fade if spec.lead_in > 0 else 1.0)
    peak = np.max(np.abs(x)) or 1.0
    return x / peak, freqs


def excite(rig, spec: ExciteSpec | None = None, **kwargs) -> Excitation:
    """An excitation of ``spec`` (or the :class:`ExciteSpec` fields as keywords) for ``rig``;
    ``allow_large=True`` (keyword) lifts the size limits of :meth:`ExciteSpec.check_grid`.

    Returns
    -------
    Excitation
        ``t`` at the rig's sample time (or ``spec.sample_time``), ``value``, the amplitude
        and every limit (module docstring) in ``limits`` [rad or rad/s], with the one
        that bound named in ``limits["binding"]``.
    """
    allow_large = kwargs.pop("allow_large", False)
    spec = spec or ExciteSpec(**kwargs)
    dt = float(spec.sample_time or rig.control.sample_time)
    n = spec.check_grid(dt, int(rig.control.substeps), allow_large=allow_large)
    t = np.arange(n) * dt
    s, freqs = _shape(t, spec)
    a = rig.actuator
    da, dp_, J, B = float(a.displacement), float(rig.pump.displacement), float(a.inertia), float(rig.friction.viscous)
    wmax = float(rig.drive.speed_limit)
    half = 0.5 * (float(a.theta_max) - float(a.theta_min))
    centre = 0.5 * (float(a.theta_max) + float(a.theta_min))
    p_max = min(float(rig.valves.relief_crack),
                float(rig.sensors.pressure_full_scale) - float(rig.valves.charge_pressure))
    tl = abs(float(rig.load.torque))
    if spec.target == "reference":
        th = s
        lim_speed = spec.speed_fraction * wmax * dp_ / da
    else:
        # the design model's response to the unit command, without load, from rest at 0 rad
        # (the hydraulic mode included: near f_h the pressure exceeds the rigid-body figure)
        from .fit import simulate_command

        import dataclasses as _dc

        unloaded = _dc.replace(rig, load=_dc.replace(rig.load, torque=0.0))
        resp = simulate_command(unloaded, t, s, plant="design")
        th, dp_unit = resp["theta"], resp["dp"]
        lim_speed = spec.speed_fraction * wmax
    d1 = np.gradient(th, dt)
    d2 = np.gradient(d1, dt)
    peak_th = np.max(np.abs(th)) or 1e-300
    limits = {"stroke": spec.stroke_fraction * half / peak_th}
    if spec.target == "reference":
        limits["pump_speed"] = lim_speed / (np.max(np.abs(d1)) or 1e-300)
    else:
        limits["pump_speed"] = lim_speed
    room = da * spec.pressure_fraction * p_max - tl
    if room <= 0:
        raise ConfigError(f"the load torque {tl:g} N m needs more than {100 * spec.pressure_fraction:g} % of the "
                          f"rig's pressure limit {p_max:g} Pa: no room for excitation")
    if spec.target == "reference":
        torque_unit = np.abs(J * d2 + B * d1)
    else:
        torque_unit = np.abs(da * dp_unit)
    limits["pressure"] = room / (np.max(torque_unit) or 1e-300)
    binding = min(("stroke", "pump_speed", "pressure"), key=lambda k: limits[k])
    amp_max = limits[binding]
    if spec.amplitude is not None:
        if spec.amplitude > amp_max * (1 + 1e-9):
            raise ConfigError(f"--amplitude {spec.amplitude:g} {'rad' if spec.target == 'reference' else 'rad/s'} "
                              f"exceeds the rig's {binding} limit {amp_max:.4g}: expected at most that")
        amp, binding = float(spec.amplitude), "given"
    else:
        amp = float(amp_max)
    value = (centre + amp * s) if spec.target == "reference" else amp * s
    ang = amp * th
    limits = {k: float(v) for k, v in limits.items()}
    limits.update({
        "binding": binding,
        "peak_angle_rad": float(np.max(np.abs(ang))),
        "peak_pump_speed_rad_s": float(np.max(np.abs(amp * d1)) * da / dp_) if spec.target == "reference" else amp,
        "peak_pressure_difference_pa": float((amp * np.max(torque_unit) + tl) / da),
        "pressure_limit_pa": p_max, "speed_limit_rad_s": wmax, "half_stroke_rad": half,
    })
    cf = _crest(s[t >= spec.lead_in])
    return Excitation(spec, t, value, amp, limits, cf, [float(f) for f in freqs])
