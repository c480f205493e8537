"""The circulation: the Windkessel, the ventricle, the actuation, and the tube coupled to them, sampled as on the rig.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._errors import HeartError
from .._misc import is_traced
from .._model import Tube
from .._rig import VirtualRig
from .._statics import equilibrium
from ..constants import ML, MMHG

# published figures the report sets beside ours
PUBLISHED = {
    "in_vitro_heart_energy_saved_percent": 5.5,  # Almanza et al., Adv. Sci. 2021
    "in_vitro_energy_saved_mJ_per_cycle": 47.0,
    "in_vivo_end_diastolic_change_percent": -5.0,  # porcine study of the same device
    "in_vivo_lv_pressure_change_percent": -1.0,
    "in_vivo_early_diastolic_change_percent": 2.0,
}


def _f64(x):
    return jnp.asarray(x, jnp.float64)


def _positive(obj, names):
    for n in names:
        v = getattr(obj, n)
        if not is_traced(v) and not float(v) > 0:
            raise HeartError(f"{type(obj).__name__}.{n} = {float(v)} must be > 0")


class Windkessel(eqx.Module):
    """Three-element Windkessel, SI units: `Z_c` [Pa·s/m³], `compliance` [m³/Pa],
    `R_p` [Pa·s/m³], `P_venous` [Pa]. Defaults: 0.05 mmHg·s/mL, 1.0 mL/mmHg,
    1.1 mmHg·s/mL, 5 mmHg."""

    Z_c: Float[Array, ""] = eqx.field(default=0.05 * MMHG / ML, converter=_f64)
    compliance: Float[Array, ""] = eqx.field(default=1.0 * ML / MMHG, converter=_f64)
    R_p: Float[Array, ""] = eqx.field(default=1.1 * MMHG / ML, converter=_f64)
    P_venous: Float[Array, ""] = eqx.field(default=5.0 * MMHG, converter=_f64)

    def __check_init__(self):
        _positive(self, ("Z_c", "compliance", "R_p"))


class Heart(eqx.Module):
    """The ventricle as a flow source: `rate` [Hz] (default 75 bpm), `stroke_volume`
    [m³] (None: the `cardiac_output` [m³/s], default 5.25 L/min, divided by the rate —
    70 mL at 75 bpm, so the mean pressure stays ~100 mmHg at any rate), `ejection_time`
    [s] (None: Weissler, 0.413 − 0.0017·HR)."""

    rate: Float[Array, ""]
    stroke_volume: Float[Array, ""]
    ejection_time: Float[Array, ""] | None

    def __init__(self, rate=75.0 / 60.0, stroke_volume=None, ejection_time=None, cardiac_output=5.25e-3 / 60.0):
        self.rate = _f64(rate)
        self.stroke_volume = _f64(cardiac_output) / self.rate if stroke_volume is None else _f64(stroke_volume)
        self.ejection_time = None if ejection_time is None else _f64(ejection_time)

    def __check_init__(self):
        _positive(self, ("rate", "stroke_volume"))
        if not is_traced((self.rate, self.ejection_time)) and not self.t_ej < self.period:
            raise HeartError(f"ejection time {float(self.t_ej):.3g} s must be shorter than the beat "
                             f"({float(self.period):.3g} s at {float(self.rate) * 60:.4g} bpm)")

    @property
    def period(self):
        return 1.0 / self.rate

    @property
    def t_ej(self):
        if self.ejection_time is not None:
            return _f64(self.ejection_time)
        return 0.413 - 0.0017 * self.rate * 60.0

    def flow(self, t):
        """$Q_v(t)$ [m³/s]; ejection starts at $t = 0, T, 2T, \\dots$"""
        tau = jnp.mod(t, self.period)
        on = tau < self.t_ej
        return jnp.where(on, 2 * self.stroke_volume / self.t_ej * jnp.sin(jnp.pi * tau / self.t_ej) ** 2, 0.0)


def _smooth(x):
    x = jnp.clip(x, 0.0, 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x**2)


class Activation(eqx.Module):
    """The voltage of one beat (see the module docstring): on `lead` [s] before the
    start of ejection, off `lag` [s] after its end, ramps `rise`, `fall` [s], peak
    `amplitude` [V]. `Activation.off()` is the inactive tube."""

    amplitude: Float[Array, ""] = eqx.field(default=4.5e3, converter=_f64)
    lead: Float[Array, ""] = eqx.field(default=0.03, converter=_f64)
    lag: Float[Array, ""] = eqx.field(default=0.0, converter=_f64)
    rise: Float[Array, ""] = eqx.field(default=0.02, converter=_f64)
    fall: Float[Array, ""] = eqx.field(default=0.02, converter=_f64)

    @staticmethod
    def off() -> Activation:
        return Activation(amplitude=0.0)

    def __check_init__(self):
        if is_traced(self):
            return
        if not float(self.amplitude) >= 0:
            raise HeartError(f"activation amplitude {float(self.amplitude)} V must be >= 0")
        for n in ("rise", "fall"):
            if not float(getattr(self, n)) > 0:
                raise HeartError(f"activation {n} = {float(getattr(self, n))} s must be > 0")

    def check(self, heart: Heart) -> None:
        """The pulse (lead + ejection + lag + fall) must fit in one beat."""
        if is_traced((self, heart)):
            return
        on = float(self.lead + heart.t_ej + self.lag)
        if not on > float(self.rise):
            raise HeartError(f"the pulse is on for {on * 1e3:.0f} ms, shorter than its rise "
                             f"{float(self.rise) * 1e3:.0f} ms; raise lead or lag")
        if not on + float(self.fall) < float(heart.period):
            raise HeartError(f"the pulse (lead {float(self.lead) * 1e3:.0f} ms + ejection "
                             f"{float(heart.t_ej) * 1e3:.0f} ms + lag {float(self.lag) * 1e3:.0f} ms + fall "
                             f"{float(self.fall) * 1e3:.0f} ms) is longer than a beat "
                             f"({float(heart.period) * 1e3:.0f} ms)")

    def __call__(self, t, heart: Heart):
        T = heart.period
        phi = jnp.mod(t + self.lead, T)  # time since the voltage was switched on
        on = self.lead + heart.t_ej + self.lag
        return self.amplitude * (_smooth(phi / self.rise) - _smooth((phi - on) / self.fall))


class HeartRun(eqx.Module):
    """A run of the tube in the circulation, one row per sample: `ts`, tube `states`,
    `P_c`, aortic pressure `P_ao`, ventricular `flow`, tube `volume` (swept volume),
    `voltage`, amplifier `current`, electric `field`, and `tripped` (breakdown guard)."""

    ts: Float[Array, " n"]
    states: Float[Array, "n state"]
    P_c: Float[Array, " n"]
    P_ao: Float[Array, " n"]
    flow: Float[Array, " n"]
    volume: Float[Array, " n"]
    radius: Float[Array, " n"]
    voltage: Float[Array, " n"]
    current: Float[Array, " n"]
    field: Float[Array, " n"]
    tripped: Array


def aortic_pressure(tube: Tube, wk: Windkessel, x, P_c, Q_v):
    """$P_{ao} = P_c + Z_c (Q_v - S(r) p/m)$."""
    return P_c + wk.Z_c * (Q_v - tube.surface(x[0]) * x[1] / tube.geometry.m)


def coupled_vector_field(tube: Tube, wk: Windkessel, heart: Heart, t, x, P_c, u):
    """$(\\dot x, \\dot P_c)$ of the tube in the circulation (module docstring)."""
    Qv = heart.flow(t)
    Q_tube = tube.surface(x[0]) * x[1] / tube.geometry.m
    P_ao = P_c + wk.Z_c * (Qv - Q_tube)
    dPc = (Qv - Q_tube - (P_c - wk.P_venous) / wk.R_p) / wk.compliance
    return tube.vector_field(x, P_ao, u), dPc


def initial_state(tube: Tube, wk: Windkessel, heart: Heart):
    """Start at the mean: $P_c$ = mean arterial pressure ($P_v$ + SV·rate·$R_p$) and the
    tube at rest there, u = 0 (its creep branches unloaded, as at any equilibrium)."""
    P_mean = wk.P_venous + heart.stroke_volume * heart.rate * wk.R_p
    return equilibrium(tube, P_mean, 0.0), P_mean


def simulate_heartbeat(rig: VirtualRig, activation: Activation, n_beats: int, *, heart: Heart | None = None,
                       windkessel: Windkessel | None = None, substeps: int = 1, x0=None) -> HeartRun:
    """`n_beats` beats of the tube in the circulation, sampled at the rig's rate (the
    amplifier's range, gain and zero-order hold; the breakdown guard on $u/h_a$).
    Pure and differentiable in every parameter (tube, circulation, activation).
    `x0` = (tube state, P_c) defaults to `initial_state`. One RODAS4 step per sample
    by default (`substeps`); the fast mode $Z_c S^2/m$ (~20 µs) is damped by the
    L-stable method, and `tests/test_heart.py` compares the beat's figures with finer
    steps."""
    heart = Heart() if heart is None else heart
    wk = Windkessel() if windkessel is None else windkessel
    if not (isinstance(n_beats, int) and n_beats >= 1):
        raise HeartError(f"n_beats = {n_beats!r} must be an integer >= 1")
    activation.check(heart)
    n = int(round(n_beats * float(heart.period) * rig.sample_rate)) if not is_traced(heart.rate) else None
    if n is None:
        raise HeartError("the heart rate sets the number of samples: it cannot be traced (vmap over "
                         "activations or tubes instead)")
    if x0 is None:
        # found (and, for concrete arguments, checked) outside the compiled run: a compiled
        # check calls back to the host, and JAX does not keep such a program in its
        # persistent cache
        x0 = initial_state(rig.tube, wk, heart)
    return _heartbeat(rig, activation, heart, wk, n, substeps, x0)


@eqx.filter_jit
def _heartbeat(rig, activation, heart, wk, n, substeps, x0):
    tube = rig.tube
    dt = rig.dt
    s = tube.state_scale()
    Ps = 1e4
    N = tube.n_state
    x_init, Pc_init = x0

    def rhs(t, z, u):
        dx, dPc = coupled_vector_field(tube, wk, heart, t, z[:N] * s, z[N] * Ps, u)
        return jnp.concatenate([dx / s, (dPc / Ps)[None]])

    def sample(carry, k):
        z, u_prev, tripped = carry
        t = k * dt
        x = z[:N] * s
        u, field, tripped = rig.actuate(activation(t, heart) / rig.amplifier.gain, u_prev, x, tripped)
        # LAPACK: the timing optimisation differentiates this loop in reverse mode
        z_next = rig.hold(rhs, t, z, u, substeps=substeps, linalg="lapack")
        return (z_next, u, tripped), (z, u, field, tripped)

    z0 = jnp.concatenate([x_init / s, jnp.asarray(Pc_init / Ps)[None]])
    _, (zs, us, fields, tripped) = jax.lax.scan(sample, (z0, jnp.zeros(()), jnp.zeros((), bool)), jnp.arange(n))
    ts = jnp.arange(n) * dt
    xs, Pc = zs[:, :N] * s[None, :], zs[:, N] * Ps
    Qv = jax.vmap(heart.flow)(ts)
    P_ao = jax.vmap(lambda x, p, q: aortic_pressure(tube, wk, x, p, q))(xs, Pc, Qv)
    return HeartRun(ts=ts, states=xs, P_c=Pc, P_ao=P_ao, flow=Qv, volume=jax.vmap(tube.swept_volume)(xs[:, 0]),
                    radius=jax.vmap(tube.radius)(xs), voltage=us, current=jax.vmap(tube.current)(xs, us),
                    field=fields, tripped=tripped)


def _layout(heart: Heart, dt: float, early: float = 0.1):
    """Samples per beat, samples to the end of ejection and to the end of early diastole
    (Python ints: the heart's timing is concrete)."""
    spb = int(round(float(heart.period) / dt))
    k_ej = int(round(float(heart.t_ej) / dt))
    return spb, k_ej, k_ej + max(1, int(round(early / dt)))
