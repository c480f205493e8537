"""jaxdea vs scipy on the Θ2 campaign (10 s, 5 kV step with 20 ms rise, 107.4 mmHg,
started at the u = 0 equilibrium, saved at 1 kHz), side by side in one run.

Prints: compile time apart from run time; time per simulation after compilation; the
error of each against a scipy Radau rtol = 1e-12 reference; scipy's best stiff solver
(LSODA, BDF, Radau) at the loosest tolerance that is at least as accurate as jaxdea's
default; diffrax's Kvaerno3 and jaxdea's RODAS4 as a diffrax solver as rows, every row
timed in the same interleaved rounds (of back-to-back blocks); a batch of B parameter sets
(every parameter within ±5 %, each from its own equilibrium, each member its own adaptive
loop, split over the host devices: one per core unless `--devices N`) against a scipy
loop over the same sets, in alternating rounds; and the ratios, of the batch also per core.

    python benchmarks/bench_simulate.py [--batch 1000] [--scipy-batch 20] [--devices 1]
"""

import argparse
import os
import platform
import sys
import time

if __name__ == "__main__":
    # host devices for the batch (jaxdea's default: one per core); read when jaxdea is imported
    _devices = next((a.split("=")[1] for a in sys.argv if a.startswith("--devices=")), None)
    if _devices is None and "--devices" in sys.argv:
        _devices = sys.argv[sys.argv.index("--devices") + 1]
    if _devices is not None:
        os.environ["JAXDEA_CPU_DEVICES"] = str(int(_devices))

import diffrax  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from numpy_model import elements, vector_field  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

import jaxdea  # noqa: E402
from jaxdea._tuning import _sharded_vmap  # noqa: E402

P = 107.4 * jaxdea.units.MMHG
STEP = jaxdea.rate_limited_step(5e3, 0.0, 20e-3)
TS = np.linspace(0.0, 10.0, 10001)


def numpy_rhs(params, geometry):
    """The same vector field in plain NumPy, closed forms (5), (17), (19): scipy's best case.
    `f(t, x)` applies STEP; `f(t, x, u)` a held voltage `u` instead."""
    field = vector_field(params, geometry)

    def f(t, x, u=None):
        if u is None:
            u = min(max(t / 0.02, 0.0), 1.0) * 5e3  # STEP, in plain Python
        return field(x, P, u)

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
    _, C, _, Rs, _, _ = elements(tube.params, tube.geometry)(xs[:, 0])
    i = (us - xs[:, -1] / C) / Rs
    return R, i


def timeit(fn, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def diffrax_rodas4(tube, x0, rtol):
    """jaxdea's RODAS4 as a diffrax solver, through diffeqsolve (same stops, tolerances)."""
    sc = tube.state_scale()

    @jax.jit
    def run(x0):
        def rhs(t, z, _):
            return tube.vector_field(z * sc, P, STEP(t)) / sc

        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(rhs), jaxdea.Rodas4(), TS[0], TS[-1], None, x0 / sc, saveat=diffrax.SaveAt(ts=TS),
            stepsize_controller=diffrax.ClipStepSizeController(
                diffrax.PIDController(rtol=rtol, atol=rtol), step_ts=jnp.array([0.0, 0.02])),
            max_steps=100_000)
        xs = sol.ys * sc
        return xs[:, 0] + tube.geometry.r0, jax.vmap(tube.current)(xs, jax.vmap(STEP)(jnp.asarray(TS)))

    return run


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--scipy-batch", type=int, default=20, help="members of the scipy loop actually run")
    ap.add_argument("--devices", type=int, default=None, help="host devices for the batch (default: one per core)")
    ap.add_argument("--rounds", type=int, default=15, help="interleaved timing rounds of the single run")
    args = ap.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, {jax.device_count()} "
          f"JAX device(s) ({jax.devices()[0].platform}), jax {jax.__version__}; XLA option: {jaxdea.XLA_OPTION}")
    tube = jaxdea.Tube()
    x0 = jaxdea.equilibrium(tube, P, 0.0)

    t0 = time.perf_counter()
    R_ref, i_ref = scipy_run(tube, "Radau", 1e-12, x0)
    print(f"reference: scipy Radau rtol=atol=1e-12 ({time.perf_counter() - t0:.1f} s)")

    def jaxdea_outputs(opts):
        def out():
            tr = jaxdea.simulate(tube, P, STEP, TS, options=opts)
            return jax.block_until_ready((tr.radius, tr.current))
        return out

    def accuracy(R, i):
        return float(np.max(np.abs(np.asarray(R) - R_ref))), float(np.max(np.abs(np.asarray(i) - i_ref)))

    opts = jaxdea.SolverOptions()
    kv = jaxdea.SolverOptions(method="kvaerno3")
    run_dfx = diffrax_rodas4(tube, x0, opts.rtol)
    default = f"simulate, default ({opts.method}, rtol=atol={opts.rtol:g})"
    kvaerno = f"simulate, diffrax Kvaerno3 rtol=atol={kv.rtol:g}"
    dfx = "diffrax.diffeqsolve with jaxdea.Rodas4, PID"
    rows = {default: jaxdea_outputs(opts), kvaerno: jaxdea_outputs(kv),
            dfx: lambda: jax.block_until_ready(run_dfx(x0))}
    compile_s, err = {}, {}
    for label, run in rows.items():
        t0 = time.perf_counter()
        R, i = run()
        compile_s[label] = time.perf_counter() - t0 - timeit(run, 3)
        err[label] = accuracy(R, i)
    eR, ei = err[default]
    steps = int(jaxdea.simulate(tube, P, STEP, TS, options=opts).num_steps)

    print("\nscipy (NumPy closed-form vector field, finite-difference Jacobian), the loosest rtol at least as "
          "accurate as jaxdea's default:")
    candidates = []
    for method in ("LSODA", "BDF", "Radau"):
        for rtol in (1e-6, 1e-7, 1e-8, 1e-9, 1e-10):
            R, i = scipy_run(tube, method, rtol, x0)
            e1, e2 = np.max(np.abs(R - R_ref)), np.max(np.abs(i - i_ref))
            if e1 <= eR and e2 <= ei:
                label = f"scipy {method} rtol={rtol:g}"
                rows[label] = (lambda method=method, rtol=rtol: scipy_run(tube, method, rtol, x0))
                err[label] = (e1, e2)
                candidates.append(label)
                break
        else:
            print(f"  {method:6s}: no rtol down to 1e-10 reached jaxdea's accuracy")

    # every row timed in the same rounds, so that a change in the machine's speed during
    # the run falls on all of them alike. In a round each row runs back to back for about
    # 50 ms (a block), so that every row is timed in its steady state, as a fit or a sweep
    # runs it; the time per run is the best block's mean
    block = {label: max(1, round(0.05 / timeit(run, 2))) for label, run in rows.items()}
    rounds = {label: [] for label in rows}
    for _ in range(args.rounds):
        for label, run in rows.items():
            t0 = time.perf_counter()
            for _ in range(block[label]):
                run()
            rounds[label].append((time.perf_counter() - t0) / block[label])
    best = {label: min(v) for label, v in rounds.items()}
    print(f"\none 10 s run, best of {args.rounds} interleaved rounds of ~50 ms blocks per row (compile = first call "
          "minus one run; jaxdea's runs return radius and current at 10001 times):")
    for label in rows:
        extra = f"compile {compile_s[label]:5.1f} s, " if label in compile_s else " " * 19
        n = f", {steps} steps" if label == default else ""
        print(f"  {label:46s} {extra}{best[label] * 1e3:8.2f} ms per run{n}; max|ΔR| = {err[label][0]:.2e} m, "
              f"max|Δi| = {err[label][1]:.2e} A")
    sp = min(candidates, key=best.get)
    one, t_sp = best[default], best[sp]
    m_sp, r_sp = sp.split()[1], float(sp.split("rtol=")[1])
    print(f"\nONE SIMULATION: jaxdea {one * 1e3:.2f} ms vs {sp} {t_sp * 1e3:.1f} ms "
          f"-> ratio {t_sp / one:.1f}x (target >= 30x); diffrax Kvaerno3 {t_sp / best[kvaerno]:.1f}x, "
          f"diffrax + jaxdea.Rodas4 {t_sp / best[dfx]:.1f}x")

    # batch of parameter sets
    B = args.batch
    key = jax.random.PRNGKey(0)
    base = jaxdea.TubeParams()
    leaves, treedef = jax.tree_util.tree_flatten(base)
    keys = jax.random.split(key, len(leaves))
    factors = [np.asarray(jax.random.uniform(k, (B,) + leaf.shape, minval=0.95, maxval=1.05))
               for leaf, k in zip(leaves, keys)]
    batch = jax.tree_util.tree_unflatten(treedef, [leaf * f for leaf, f in zip(leaves, factors)])

    def member(p):
        tr = jaxdea.simulate(jaxdea.Tube(p), P, STEP, TS, options=opts)
        return tr.radius, tr.num_steps

    t0 = time.perf_counter()
    R_b, steps_b = jax.block_until_ready(_sharded_vmap(member, batch, ()))
    first = time.perf_counter() - t0
    nloop = min(args.scipy_batch, B)
    # starting equilibria outside the timed loop (one jitted vmap), so scipy is timed alone
    x0s = np.asarray(jax.jit(jax.vmap(lambda p: jaxdea.equilibrium(jaxdea.Tube(p), P, 0.0)))(batch))
    tubes = [jaxdea.Tube(jax.tree_util.tree_map(lambda x: x[j], batch)) for j in range(nloop)]

    def scipy_loop():
        return [scipy_run(tubes[j], m_sp, r_sp, x0s[j])[0] for j in range(nloop)]

    t_batch = t_loop = np.inf
    for _ in range(2):  # interleaved rounds, the best of each
        t0 = time.perf_counter()
        jax.block_until_ready(_sharded_vmap(member, batch, ()))
        t_batch = min(t_batch, time.perf_counter() - t0)
        t0 = time.perf_counter()
        R_sp = scipy_loop()
        t_loop = min(t_loop, time.perf_counter() - t0)
    errs = [np.max(np.abs(R_sp[j] - np.asarray(R_b[j]))) for j in range(nloop)]
    per = t_batch / B
    per_sp = t_loop / nloop
    steps = np.asarray(steps_b)
    print(f"\nbatch of {B} (±5 %, {jax.device_count()} device(s), {jaxdea._tuning.batch_mode()} per device): "
          f"compile {first - t_batch:.1f} s; steps per member median {np.median(steps):.0f}, max {steps.max()}")
    print(f"BATCH: jaxdea {t_batch:.2f} s for {B} = {per * 1e3:.3f} ms per run; scipy {m_sp} rtol={r_sp:g} loop "
          f"{per_sp * 1e3:.1f} ms per run (mean of {nloop} members; max|ΔR| to jaxdea over them "
          f"{max(errs):.1e} m) -> ratio {per_sp / per:.1f}x (target >= 100x); scipy's loop runs on one core, "
          f"jaxdea's batch on {jax.device_count()} device(s): {per_sp / per / jax.device_count():.1f}x per device")


if __name__ == "__main__":
    main()
