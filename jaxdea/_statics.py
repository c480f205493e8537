"""Static equilibria of the tube: given (P, u), given (P, Q), the pre-stretch pressure,
the static voltage–radius curve and the voltage-controlled pull-in point.

At an equilibrium $p = 0$, $d_j = 0$ and the charge is set by the circuit, so every
equilibrium reduces to one scalar force balance in $r$. We bracket its first root on
the loading branch (the one reached from $r = 0$ by a quasi-static increase of the
load) on a grid, refine it by Newton, and differentiate it by the implicit function
theorem. Everything is jit/vmap/grad-friendly; outside jit a missing root raises
`StaticsError`, inside jit `eqx.error_if` does.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._errors import ControlError, ParameterError, StaticsError
from ._misc import is_traced
from ._model import Tube
from .constants import MMHG

_GRID = 1024
_NEWTON = 30


def _r_range(tube: Tube):
    r0 = tube.geometry.r0
    return -0.3 * r0, 1.5 * r0


def _root(f, lo, hi):
    """The first root of `f` on [lo, hi] where it changes sign from + to -, and whether
    there is one (the root is NaN where there is none).

    `f(r)` is the net outward force: positive below the equilibrium, negative above.
    The root carries implicit-function derivatives.
    """
    grid = jnp.linspace(lo, hi, _GRID)
    vals = jax.vmap(f)(jax.lax.stop_gradient(grid))
    vals = jax.lax.stop_gradient(vals)
    change = (vals[:-1] > 0) & (vals[1:] <= 0)
    found = jnp.any(change)
    i = jnp.argmax(change)
    a, b = grid[i], grid[i + 1]
    fa = vals[i]

    def body(state):
        a, b, fa, x = state
        fx, dfx = jax.value_and_grad(f)(x)
        # shrink the bracket [a, b] around the sign change, then take Newton's step
        # if it stays inside, else bisect
        same = jnp.sign(fx) == jnp.sign(fa)
        a, fa, b = jnp.where(same, x, a), jnp.where(same, fx, fa), jnp.where(same, b, x)
        newton = x - fx / dfx
        inside = (newton >= jnp.minimum(a, b)) & (newton <= jnp.maximum(a, b)) & jnp.isfinite(newton)
        x = jnp.where(fx == 0, x, jnp.where(inside, newton, 0.5 * (a + b)))
        return a, b, fa, x

    init = jax.lax.stop_gradient((a, b, fa, 0.5 * (a + b)))
    _, _, _, x = jax.lax.fori_loop(0, _NEWTON, lambda _, s: jax.lax.stop_gradient(body(s)), init)
    # two Newton steps from the root carry the derivatives, and their value (the root's, to
    # rounding) is dropped: the first gives the implicit function's dr/dθ = -(∂f/∂θ)/(∂f/∂r),
    # the second its second derivatives too (the Newton map is stationary at the root), which
    # derivatives of sensitivities (the experiment design's) need
    def newton(y):
        fy, dfy = jax.value_and_grad(f)(y)
        return y - fy / dfy

    y = newton(newton(x))
    root = x + (y - jax.lax.stop_gradient(y))
    return jnp.where(found, root, jnp.nan), found


def _checked_root(root, found, lo, hi, what: str, check: bool = True):
    """`root` from `_root`, with `StaticsError` where there is none (outside jit), or
    `eqx.error_if` (inside); with `check=False` the NaN as it is."""
    if not check:
        return root
    if not is_traced(found):
        if not bool(found):
            raise StaticsError(f"no {what}: the force balance has no root for r in "
                               f"[{float(lo)*1e3:.2f}, {float(hi)*1e3:.2f}] mm")
        return root
    return eqx.error_if(root, ~found, f"jaxdea: no {what} (force balance has no root)")


def _net_force_voltage(tube: Tube, pressure, voltage):
    def f(r):
        Rs, Rp = tube.series_resistance(r), tube.parallel_resistance(r)
        v = voltage * Rp / (Rs + Rp)
        return (tube.surface(r) * pressure + 0.5 * v**2 * jax.grad(tube.capacitance)(r)
                - jax.grad(tube.elastic_energy)(r))
    return f


def _net_force_charge(tube: Tube, pressure, charge):
    def f(r):
        return tube.surface(r) * pressure - jax.grad(
            lambda s: tube.elastic_energy(s) + charge**2 / (2 * tube.capacitance(s)))(r)
    return f


# the roots as compiled programs, one for every tube and load: the public functions are
# called outside jit as often as inside (a controller's set point, a record's start)
@jax.jit
def _equilibrium_root(tube: Tube, pressure, voltage):
    return _root(_net_force_voltage(tube, pressure, voltage), *_r_range(tube))


@jax.jit
def _equilibrium_charge_root(tube: Tube, pressure, charge):
    return _root(_net_force_charge(tube, pressure, charge), *_r_range(tube))


def equilibrium(tube: Tube, pressure, voltage=0.0, *, check: bool = True):
    """The equilibrium state for constant pressure $P$ [Pa] and voltage $u$ [V].

    $p = 0$, $d_j = 0$, $Q = C(r)\\, u R_p/(R_s + R_p)$ and $r$ the first root of the
    force balance on the loading branch. Raises `StaticsError` if there is none
    (e.g. $u$ beyond the pull-in voltage at that pressure); with `check=False` the
    state is NaN instead.
    """
    pressure = jnp.asarray(pressure, jnp.float64)
    voltage = jnp.asarray(voltage, jnp.float64)
    lo, hi = _r_range(tube)
    r = _checked_root(*_equilibrium_root(tube, pressure, voltage), lo, hi,
                      f"equilibrium at P={_fmt(pressure, 'Pa')}, u={_fmt(voltage, 'V')}", check)
    Rs, Rp = tube.series_resistance(r), tube.parallel_resistance(r)
    Q = tube.capacitance(r) * voltage * Rp / (Rs + Rp)
    return tube.state(r, 0.0, None, Q)


def equilibrium_charge(tube: Tube, pressure, charge):
    """The equilibrium for constant pressure $P$ [Pa] and a fixed charge $Q$ [C]
    (an open-circuit, charge-controlled tube)."""
    pressure = jnp.asarray(pressure, jnp.float64)
    charge = jnp.asarray(charge, jnp.float64)
    lo, hi = _r_range(tube)
    r = _checked_root(*_equilibrium_charge_root(tube, pressure, charge), lo, hi,
                      f"equilibrium at P={_fmt(pressure, 'Pa')}, Q={_fmt(charge, 'C')}")
    return tube.state(r, 0.0, None, charge)


def prestretch_pressure(tube: Tube, radius):
    """Pressure [Pa] that holds the tube at radius $R$ [m] with $u = 0$:
    $P = \\partial_r H_{mr}(r) / S(r)$."""
    if not is_traced(radius) and not np.all(np.asarray(radius, float) > 0):
        raise ParameterError(f"prestretch radius {np.asarray(radius).tolist()} m must be > 0")
    r = jnp.asarray(radius, jnp.float64) - tube.geometry.r0
    return jax.grad(tube.elastic_energy)(r) / tube.surface(r)


def _excess_force(tube: Tube, r, P):
    """The elastic force beyond what the pressure balances, at displacement `r` [N]."""
    return jax.grad(tube.elastic_energy)(r) - tube.surface(r) * P


def static_voltage(tube: Tube, pressure, radius):
    """The constant voltage [V] that holds radius $R$ [m] at pressure $P$ [Pa]
    (NaN where no voltage can: below the pressure-only equilibrium)."""
    r = jnp.asarray(radius, jnp.float64) - tube.geometry.r0
    excess = _excess_force(tube, r, pressure)
    v2 = 2 * excess / jax.grad(tube.capacitance)(r)
    Rs, Rp = tube.series_resistance(r), tube.parallel_resistance(r)
    return jnp.where(v2 >= 0, jnp.sqrt(jnp.where(v2 >= 0, v2, 0.0)), jnp.nan) * (Rs + Rp) / Rp


class StaticCurve(NamedTuple):
    radius: jax.Array  # [m]
    voltage: jax.Array  # [V]


def target_charge(tube: Tube, radius, pressure, *, check: bool = True, clamp: bool = False):
    """$Q^*(r^*, P)$ [C] for the target radius $R^*$ [m] (SPEC §5, with the pressure
    term). Raises `ControlError` for a target no voltage can reach; under jit the
    value is NaN there and `check` turns it into an `eqx.error_if`. With `clamp` an
    unreachable point gives Q* ≈ 0 instead (the best any voltage can do: none), which
    the controller uses along a reference that starts at the pre-stretch of a plant
    whose pressure differs slightly from its model's."""
    r = jnp.asarray(radius, jnp.float64) - tube.geometry.r0
    excess = _excess_force(tube, r, pressure)
    dC = jax.grad(tube.capacitance)(r)
    # the pressure-only equilibrium itself (Q* = 0) is reachable: allow round-off there
    tol = 1e-9 * (jnp.abs(tube.surface(r) * pressure) + 1.0)
    reachable = excess > -tol
    if check and not is_traced((excess, dC)):
        if not bool(reachable):
            R_eq = float(equilibrium(tube, pressure, 0.0)[0] + tube.geometry.r0)
            raise ControlError(
                f"target radius {float(radius) * 100:.4g} cm is unreachable at P = "
                f"{float(pressure) / MMHG:.4g} mmHg: the pressure alone holds the tube at "
                f"{R_eq * 100:.4g} cm and the electrostatic force only expands it; choose a target "
                f"above {R_eq * 100:.4g} cm (and below pull-in)")
    # a floor of 1e-9 N keeps d/dr finite at the pressure-only equilibrium (Q* ~ 1e-9 C there)
    Q = tube.capacitance(r) * jnp.sqrt(2 * jnp.maximum(excess, 1e-9) / dC)
    Q = jnp.where(reachable | clamp, Q, jnp.nan)
    if check and is_traced(Q):
        Q = eqx.error_if(Q, ~(reachable | clamp), "target radius unreachable: at or below the pressure-only "
                                                  "equilibrium")
    return Q


def static_curve(tube: Tube, pressure, num: int = 400, radius_max=None) -> StaticCurve:
    """The static voltage–radius curve at pressure $P$, from the $u = 0$ equilibrium
    up to `radius_max` (default: 1.5 r0 beyond r0)."""
    r_start = equilibrium(tube, pressure, 0.0)[0] + tube.geometry.r0
    r_end = tube.geometry.r0 * 2.5 if radius_max is None else radius_max
    R = jnp.linspace(r_start, r_end, num)
    return StaticCurve(R, jax.vmap(lambda s: static_voltage(tube, pressure, s))(R))


class PullIn(NamedTuple):
    radius: jax.Array  # [m]
    voltage: jax.Array  # [V]


def pull_in(tube: Tube, pressure, *, check: bool = True) -> PullIn:
    """Voltage-controlled pull-in (electromechanical instability) at pressure $P$:
    the first maximum of the static voltage–radius curve, where $du/dR = 0$. Where there
    is none (or no equilibrium at $P$), `StaticsError`; under jit `eqx.error_if`, and with
    `check=False` NaN, for a caller that checks on the host."""
    pressure = jnp.asarray(pressure, jnp.float64)
    R0 = equilibrium(tube, pressure, 0.0, check=check)[0] + tube.geometry.r0
    r0 = tube.geometry.r0
    # the search interval in displacement: from just beyond the u = 0 equilibrium to a radius of 2.5 r0
    lo, hi = R0 + 1e-6 - r0, 1.5 * r0
    R = _checked_root(*_pull_in_root(tube, pressure, lo, hi), lo, hi, f"pull-in point at P={_fmt(pressure, 'Pa')}",
                      check) + r0
    return PullIn(R, static_voltage(tube, pressure, R))


@jax.jit
def _pull_in_root(tube: Tube, pressure, lo, hi):
    """The displacement of the static curve's first maximum on [lo, hi], where du/dR
    goes from + to -."""
    r0 = tube.geometry.r0
    du = jax.grad(lambda R: static_voltage(tube, pressure, R))
    return _root(lambda r: du(r + r0), lo, hi)


def _fmt(x, unit):
    if not is_traced(x):
        return f"{float(np.asarray(x)):.6g}{unit}"
    return f"<traced>{unit}"
