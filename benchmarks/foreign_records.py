"""Records of a tube written by an independent simulator, shaped as a user's lab exports:
scipy's Radau on SPEC's model in plain NumPy (`numpy_model.py`), not jaxdea's rig.

- `theta1-ramp.csv`: pressure 0 → 120 mmHg over 30 s at u = 0, 1 kHz, no current column;
- `theta2-step-4kV.csv`, `theta2-step-5kV.csv`: a prescribed, constant 107.4 mmHg, the
  voltage stepped at 0.5 s with a 20 ms rise, 10 s at 1 kHz, with the current;
- `validation-100mmHg-5kV.csv`: the same at 100 mmHg and 5 kV, marked `campaign: validation`.

No other metadata. With `noise`, each sample gets the virtual rig's sensor noise (radius
1 µm, pressure 13.3 Pa, current 2 µA; Gaussian, not quantised)."""

import os

import numpy as np
from numpy_model import radau_run

FIELDS = ("K1", "C1", "C2", "C3", "eta0", "k", "eta", "eps_r", "rho_s", "rho_p")
MMHG = 133.322387415
NOISE = {"radius_m": 1e-6, "pressure_Pa": 13.3, "current_A": 2e-6}
STEPS = (("theta2-step-4kV", 4e3, 107.4, ""), ("theta2-step-5kV", 5e3, 107.4, ""),
         ("validation-100mmHg-5kV", 5e3, 100.0, "validation"))
FIT_RECORDS = ("theta1-ramp.csv", "theta2-step-4kV.csv", "theta2-step-5kV.csv")


def truth_params(seed: int):
    """A tube within ±10 % of Table 1 (every parameter, its four creep branches included),
    drawn with NumPy."""
    import jaxdea

    rng = np.random.default_rng(seed)
    base = jaxdea.DEFAULT_PARAMS
    return jaxdea.TubeParams(*(np.asarray(getattr(base, n)) * rng.uniform(0.9, 1.1, np.shape(getattr(base, n)))
                               for n in FIELDS))


def _write(path, columns, metadata=()):
    with open(path, "x") as f:
        for key, value in metadata:
            f.write(f"# {key}: {value}\n")
        names = list(columns)
        f.write(",".join(names) + "\n")
        np.savetxt(f, np.column_stack([columns[n] for n in names]), delimiter=",", fmt="%.12g")


def write_campaign(out: str, truth, geometry, *, noise: bool = False, seed: int = 0, rtol: float = 1e-11) -> list[str]:
    """Write the four records into the folder `out` (which must not hold them yet)."""
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(seed)

    def noisy(name, x):
        return x + NOISE[name] * rng.standard_normal(x.shape) if noise else x

    paths = []
    ts = np.linspace(0.0, 30.0, 30001)
    ramp = lambda t: 120.0 * MMHG * t / 30.0
    R, _, _ = radau_run(truth, geometry, ramp, lambda t: 0.0, ts, rtol=rtol)
    paths.append(os.path.join(out, "theta1-ramp.csv"))
    _write(paths[-1], {"time_s": ts, "pressure_Pa": noisy("pressure_Pa", ramp(ts)), "voltage_V": np.zeros_like(ts),
                       "radius_m": noisy("radius_m", R)})
    ts = np.linspace(0.0, 10.0, 10001)
    for name, volts, mmhg, campaign in STEPS:
        volt = lambda t, v=volts: v * min(max((t - 0.5) / 0.02, 0.0), 1.0)
        R, i, _ = radau_run(truth, geometry, lambda t, p=mmhg: p * MMHG, volt, ts, kinks=(0.5, 0.52), rtol=rtol)
        paths.append(os.path.join(out, name + ".csv"))
        _write(paths[-1], {"time_s": ts, "pressure_Pa": noisy("pressure_Pa", np.full_like(ts, mmhg * MMHG)),
                           "voltage_V": np.array([volt(t) for t in ts]), "radius_m": noisy("radius_m", R),
                           "current_A": noisy("current_A", i)},
               [("campaign", campaign)] if campaign else ())
    return paths
