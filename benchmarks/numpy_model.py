"""The tube's elements in plain NumPy, closed forms (5), (17), (19) of the paper: the
scipy baselines' vector fields (their best case: no autodiff, no JAX dispatch)."""

import numpy as np


def elements(params, geometry):
    """`r -> (∂H_mr/∂r, C, ∂C/∂r, R_s, R_e, S)` for the given parameters."""
    p = {k: np.asarray(getattr(params, k), float) for k in ("K1", "C1", "C2", "C3", "eps_r", "rho_s", "rho_p")}
    g = {k: float(getattr(geometry, k)) for k in ("l0", "r0", "ha0", "he0", "m", "eps0", "n_layers", "volume")}

    def at(r):
        R, L = r + g["r0"], np.sqrt(r * r + g["l0"] ** 2)
        s = r / L
        lam1, lam2 = L / g["l0"], R / g["r0"]
        lam3 = 1 / (lam1 * lam2)
        I = lam1**2 + lam2**2 + lam3**2 - 3
        dlam1, dlam2 = s / g["l0"], 1 / g["r0"]
        dlam3 = -lam3 * (dlam1 / lam1 + dlam2 / lam2)
        dI = 2 * (lam1 * dlam1 + lam2 * dlam2 + lam3 * dlam3)
        dHmr = 2 * p["K1"] * (L - g["l0"]) * s + g["volume"] * (p["C1"] + 2 * p["C2"] * I + 3 * p["C3"] * I**2) * dI
        c0 = 4 * np.pi * g["n_layers"] * g["eps0"] * p["eps_r"]
        ha, he = g["ha0"] * lam3, g["he0"] * lam3
        C = c0 * R * L / ha
        dC = 2 * c0 / (g["l0"] * g["r0"] * g["ha0"]) * (R * L * L + R * R * L * s)
        Rs = g["n_layers"] * p["rho_s"] / (2 * np.pi) * L / (R * he)
        Rp = g["n_layers"] * p["rho_p"] / (4 * np.pi) * ha / (R * L)
        return dHmr, C, dC, Rs, Rs * Rp / (Rs + Rp), 4 * np.pi * (R + g["r0"]) * L

    return at


def vector_field(params, geometry):
    """SPEC's eq. (20) in plain NumPy: `f(x, P, u)` for x = [r, p, d_1 … d_n, Q]."""
    el = elements(params, geometry)
    k, eta = np.asarray(params.k, float), np.asarray(params.eta, float)
    eta0, m = float(params.eta0), float(geometry.m)
    n = k.size

    def f(x, P, u):
        r, mom, d, Q = x[0], x[1], x[2:2 + n], x[-1]
        dHmr, C, dC, Rs, Re, S = el(r)
        v = Q / C
        vel = mom / m
        out = np.empty_like(x)
        out[0] = vel
        out[1] = -(dHmr - 0.5 * v * v * dC) - eta0 * vel - np.sum(k * d) + S * P
        out[2:2 + n] = vel - k / eta * d
        out[-1] = -v / Re + u / Rs
        return out

    return f


def rest_state(params, geometry, pressure):
    """The state at rest under a constant `pressure` at u = 0: the smallest deformation where
    the static balance ∂H_mr/∂r = S(r) P holds (bracketed on a grid, then scipy's brentq),
    no creep, no charge."""
    from scipy.optimize import brentq

    el = elements(params, geometry)
    n = np.asarray(params.k).size
    balance = lambda r: el(r)[0] - el(r)[5] * pressure
    r = 0.0
    if pressure != 0:
        grid = np.linspace(0.0, 0.02, 2001)
        above = np.nonzero(balance(grid) > 0)[0]
        if above.size == 0:
            raise ValueError(f"pressure {pressure} Pa is beyond the tube's limit point")
        r = brentq(balance, grid[above[0] - 1], grid[above[0]], xtol=1e-16, rtol=1e-15)
    return np.concatenate([[r, 0.0], np.zeros(n), [0.0]])


def radau_run(params, geometry, pressure, voltage, ts, *, kinks=(), x0=None, rtol=1e-11):
    """A record's signals from scipy's Radau: `pressure(t)` and `voltage(t)` are callables,
    `kinks` the times where they are not smooth (the integration restarts there), `x0` the
    start (default: at rest under `pressure(ts[0])`). States are scaled to order one.
    Returns the radius R and the amplifier current at `ts`, and the states."""
    from scipy.integrate import solve_ivp

    ts = np.asarray(ts, float)
    n = np.asarray(params.k).size
    scale = np.concatenate([[1e-3, 1e-4], np.full(n, 1e-4), [1e-4]])
    f = vector_field(params, geometry)
    x0 = rest_state(params, geometry, pressure(ts[0])) if x0 is None else np.asarray(x0, float)
    edges = [ts[0], *sorted(t for t in kinks if ts[0] < t < ts[-1]), ts[-1]]
    z, xs = x0 / scale, []
    for i, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        last = i == len(edges) - 2
        mask = (ts >= a) & ((ts <= b) if last else (ts < b))
        sol = solve_ivp(lambda t, z: f(z * scale, pressure(t), voltage(t)) / scale, (a, b), z, method="Radau",
                        t_eval=ts[mask], rtol=rtol, atol=rtol, dense_output=True)
        if not sol.success:
            raise RuntimeError(sol.message)
        xs.append(sol.y.T)
        z = sol.sol(b)
    xs = np.concatenate(xs) * scale
    _, C, _, Rs, _, _ = elements(params, geometry)(xs[:, 0])
    us = np.array([voltage(t) for t in ts])
    return xs[:, 0] + float(geometry.r0), (us - xs[:, -1] / C) / Rs, xs
