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
