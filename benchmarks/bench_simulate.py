"""jaxdea vs scipy on the Θ2 campaign (10 s, 5 kV step with 20 ms rise, 107.4 mmHg,
started at the u = 0 equilibrium, saved at 1 kHz), side by side in one run.

Prints: compile time; time per simulation after compilation; the error of each against
a scipy Radau rtol = 1e-12 reference; scipy's best stiff solver (LSODA, BDF, Radau) at
the loosest tolerance that is at least as accurate as jaxdea's default; a vmapped batch
of B parameter sets (every parameter within ±5 %, each from its own equilibrium) against
a scipy loop over the same sets; and the ratios.

    python benchmarks/bench_simulate.py [--batch 1000] [--scipy-batch 20]
"""

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
from numpy_model import elements
from scipy.integrate import solve_ivp

import jaxdea

P = 107.4 * jaxdea.units.MMHG
STEP = jaxdea.RateLimitedStep(5e3, 0.0, 20e-3)
TS = np.linspace(0.0, 10.0, 10001)


def numpy_rhs(params, geometry):
    """The same vector field in plain NumPy, closed forms (5), (17), (19): scipy's best case."""
    el = elements(params, geometry)
    k, eta = np.asarray(params.k, float), np.asarray(params.eta, float)
    eta0, m = float(params.eta0), float(geometry.m)
    n = k.size

    def f(t, x):
        r, mom, d, Q = x[0], x[1], x[2:2 + n], x[-1]
        dHmr, C, dC, Rs, Re, S = el(r)
        v = Q / C
        u = min(max(t / 0.02, 0.0), 1.0) * 5e3  # STEP, in plain Python
        vel = mom / m
        out = np.empty_like(x)
        out[0] = vel
        out[1] = -(dHmr - 0.5 * v * v * dC) - eta0 * vel - np.sum(k * d) + S * P
        out[2:2 + n] = vel - k / eta * d
        out[-1] = -v / Re + u / Rs
        return out

    return f


def scipy_run(tube, method, rtol, x0):
    """Integrate in scaled states, split at the ramp's kinks (as jaxdea does)."""
    sc = np.asarray(tube.state_scale())
    f = numpy_rhs(tube.params, tube.geometry)
    z = np.asarray(x0) / sc
    ys = []
    for a, b, mask in [(0.0, 0.02, TS <= 0.02), (0.02, 10.0, TS > 0.02)]:
        sol = solve_ivp(lambda t, z: f(t, z * sc) / sc, (a, b), z, method=method, t_eval=TS[mask],
                        rtol=rtol, atol=rtol)
        if not sol.success:
            raise RuntimeError(sol.message)
        ys.append(sol.y.T)
        z = sol.y[:, -1]
    xs = np.concatenate(ys) * sc
    us = np.clip(TS / 0.02, 0, 1) * 5e3
    R = xs[:, 0] + float(tube.geometry.r0)
    i = np.asarray(jax.vmap(tube.current)(jnp.asarray(xs), jnp.asarray(us)))
    return R, i


def timeit(fn, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--scipy-batch", type=int, default=20, help="members of the scipy loop actually run")
    args = ap.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {jax.device_count()} JAX device(s) "
          f"({jax.devices()[0].platform}), jax {jax.__version__}")
    tube = jaxdea.Tube()
    x0 = jaxdea.equilibrium(tube, P, 0.0)

    t0 = time.perf_counter()
    R_ref, i_ref = scipy_run(tube, "Radau", 1e-12, x0)
    print(f"reference: scipy Radau rtol=atol=1e-12 ({time.perf_counter() - t0:.1f} s)")

    opts = jaxdea.SolverOptions()
    t0 = time.perf_counter()
    tr = jaxdea.simulate(tube, P, STEP, TS, options=opts)
    jax.block_until_ready(tr.radius)
    compile_s = time.perf_counter() - t0
    one = timeit(lambda: jax.block_until_ready(jaxdea.simulate(tube, P, STEP, TS, options=opts).radius), 5)
    eR = float(np.max(np.abs(np.asarray(tr.radius) - R_ref)))
    ei = float(np.max(np.abs(np.asarray(tr.current) - i_ref)))
    print(f"\njaxdea default ({opts.method}, rtol=atol={opts.rtol:g}): compile+first run {compile_s:.2f} s, "
          f"{one * 1e3:.1f} ms per run, {int(tr.num_steps)} steps; max|ΔR| = {eR:.2e} m, max|Δi| = {ei:.2e} A")

    print("\nscipy (NumPy closed-form vector field, finite-difference Jacobian):")
    best = None
    for method in ("LSODA", "BDF", "Radau"):
        for rtol in (1e-6, 1e-7, 1e-8, 1e-9, 1e-10):
            R, i = scipy_run(tube, method, rtol, x0)
            e1, e2 = np.max(np.abs(R - R_ref)), np.max(np.abs(i - i_ref))
            if e1 <= eR and e2 <= ei:
                t = timeit(lambda: scipy_run(tube, method, rtol, x0), 2)
                print(f"  {method:6s} rtol={rtol:g}: {t * 1e3:8.1f} ms; max|ΔR| = {e1:.2e} m, max|Δi| = {e2:.2e} A")
                if best is None or t < best[0]:
                    best = (t, method, rtol)
                break
        else:
            print(f"  {method:6s}: no rtol down to 1e-10 reached jaxdea's accuracy")
    t_sp, m_sp, r_sp = best
    print(f"\nONE SIMULATION: jaxdea {one * 1e3:.1f} ms vs scipy {m_sp} rtol={r_sp:g} {t_sp * 1e3:.1f} ms "
          f"-> ratio {t_sp / one:.1f}x (target >= 20x)")

    # batch of parameter sets
    B = args.batch
    key = jax.random.PRNGKey(0)
    base = jaxdea.TubeParams()
    leaves, treedef = jax.tree_util.tree_flatten(base)
    keys = jax.random.split(key, len(leaves))
    batch = jax.tree_util.tree_unflatten(treedef, [
        leaf * jax.random.uniform(k, (B,) + leaf.shape, minval=0.95, maxval=1.05) for leaf, k in zip(leaves, keys)])

    def run(p):
        return jaxdea.simulate(jaxdea.Tube(p), P, STEP, TS, options=opts).radius

    vrun = jax.jit(jax.vmap(run))
    t0 = time.perf_counter()
    jax.block_until_ready(vrun(batch))
    print(f"\nbatch of {B}: compile+first {time.perf_counter() - t0:.1f} s")
    t_batch = timeit(lambda: jax.block_until_ready(vrun(batch)), 2)
    per = t_batch / B
    nloop = min(args.scipy_batch, B)
    # starting equilibria outside the timed loop (one jitted vmap), so scipy is timed alone
    x0s = np.asarray(jax.jit(jax.vmap(lambda p: jaxdea.equilibrium(jaxdea.Tube(p), P, 0.0)))(batch))
    tubes = [jaxdea.Tube(jax.tree_util.tree_map(lambda x: x[j], batch)) for j in range(nloop)]
    t0 = time.perf_counter()
    for j in range(nloop):
        scipy_run(tubes[j], m_sp, r_sp, x0s[j])
    per_sp = (time.perf_counter() - t0) / nloop
    print(f"BATCH: jaxdea vmap {t_batch:.2f} s for {B} = {per * 1e3:.2f} ms per run; scipy {m_sp} loop "
          f"{per_sp * 1e3:.1f} ms per run (mean of {nloop} members) -> ratio {per_sp / per:.1f}x (target >= 200x)")


if __name__ == "__main__":
    main()
