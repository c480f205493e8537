"""The Fig. 14 sweep over several JAX *processes* (multi-host), tried on one machine:
N local processes, each with `--devices` CPU devices, join through `jax.distributed`
and split the batch; every process gets all metrics, equal to a single-process run.

    python experiments/multihost_sweep.py [--processes 2] [--devices 2] [--duration 0.2]

On a cluster each host runs the same script body with its own process id, e.g. with
SLURM (`jax.distributed.initialize()` reads the SLURM variables by itself):

    srun --nodes 4 --ntasks-per-node 1 python -c "import jax; jax.distributed.initialize(); \\
        import jaxdea.cli; jaxdea.cli.main(['sweep', '--samples', '100000', '--out', 'mc'])"

(only process 0 should write files: the CLI does so, see `jaxdea sweep`).
"""

import argparse
import json
import os
import subprocess
import sys

WORKER = r"""
import json, os, sys
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(coordinator_address=os.environ["COORD"], num_processes=int(os.environ["NPROC"]),
                           process_id=int(os.environ["PID"]))
import numpy as np
from jaxdea._tuning import Scenario, one_at_a_time_sweep
sc = Scenario(duration=float(os.environ["DURATION"]))
out = one_at_a_time_sweep(scenario=sc, params=("C1", "eps_r", "rho_s"), shard=True)["metrics"]
print("RESULT " + json.dumps({"process": jax.process_index(), "devices": len(jax.devices()),
                             "local": len(jax.local_devices()),
                             "sse": np.asarray(out["steady_state_error_m"]).tolist()}), flush=True)
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--devices", type=int, default=2, help="CPU devices per process")
    ap.add_argument("--duration", type=float, default=0.2)
    ap.add_argument("--port", type=int, default=12391)
    args = ap.parse_args()
    procs = []
    for i in range(args.processes):
        env = dict(os.environ, COORD=f"localhost:{args.port}", NPROC=str(args.processes), PID=str(i),
                   DURATION=str(args.duration), JAX_PLATFORMS="cpu",
                   XLA_FLAGS=f"--xla_force_host_platform_device_count={args.devices}")
        procs.append(subprocess.Popen([sys.executable, "-c", WORKER], env=env, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True))
    results = []
    for p in procs:
        out, err = p.communicate(timeout=900)
        if p.returncode != 0:
            sys.exit(f"a worker failed:\n{err[-3000:]}")
        results.append(json.loads(next(ln for ln in out.splitlines() if ln.startswith("RESULT "))[7:]))
    # the same sweep in this one process, one device, for comparison
    from jaxdea._tuning import Scenario, one_at_a_time_sweep

    ref = one_at_a_time_sweep(scenario=Scenario(duration=args.duration), params=("C1", "eps_r", "rho_s"),
                      shard=False)["metrics"]["steady_state_error_m"]
    for r in results:
        diff = max(abs(a - b) for a, b in zip(r["sse"], ref))
        print(f"process {r['process']}: {r['local']} local of {r['devices']} devices; max |Δ steady-state error| "
              f"against one process, one device: {diff:.2e} m")
    worst = max(max(abs(a - b) for a, b in zip(r["sse"], ref)) for r in results)
    print("identical to round-off" if worst < 1e-15 else f"DIFFERENT: {worst:.3e} m")


if __name__ == "__main__":
    main()
