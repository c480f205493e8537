"""The heartbeat: the tube as a piece of the aorta in a circulation.

Model. A ventricle ejects a prescribed flow $Q_v(t)$ into the aortic root, where the
tube sits; behind it a three-element Windkessel (Westerhof): characteristic impedance
$Z_c$ in series with a compliance $C$ that drains through the peripheral resistance
$R_p$ to the venous pressure $P_v$. The tube's own volume is an extra, active
compliance at the root: with $V(r)$ its swept volume (`Tube.swept_volume`, whose
derivative is the pressure area $S(r)$, so that $P\\,\\dot V$ is exactly the power of
the tube's pressure port) the flow into the tube is $S(r)\\dot r = S(r)\\,p/m$, and

$$P_{ao} = P_c + Z_c\\,(Q_v - S(r)\\,p/m), \\qquad
C\\,\\dot P_c = Q_v - S(r)\\,p/m - (P_c - P_v)/R_p,$$

with the tube's port-Hamiltonian dynamics driven by $P_{ao}$ and the voltage. The
aortic pressure is therefore a state the tube itself changes. The coupled system keeps
a power balance (tested): $\\frac{d}{dt}(H + \\tfrac12 C P_c^2) = P_{ao} Q_v + u\\,i -
(\\text{tube losses}) - Z_c Q_z^2 - P_c (P_c - P_v)/R_p$ with $Q_z = Q_v - S\\dot r$.
Blood inertia in the tube is neglected (its mass is the elastomer's).

The ventricle: $Q_v = 2\\,SV/T_{ej} \\cdot \\sin^2(\\pi\\tau/T_{ej})$ for the time $\\tau$
since the start of ejection, $\\tau < T_{ej}$, else 0 (a closed aortic valve), with the
ejection time of Weissler's regression, $T_{ej} = 0.413 - 0.0017\\,HR$ [s, HR in bpm].
Defaults (adult, Westerhof et al., Med. Biol. Eng. Comput. 47, 2009): $Z_c$ = 0.05,
$R_p$ = 1.1 mmHg·s/mL, $C$ = 1.0 mL/mmHg, $P_v$ = 5 mmHg, SV = 70 mL, 75 bpm; the
default tube adds ~0.7 mL/mmHg of its own, so the pulse pressure is ~40 mmHg around a
mean of ~100 mmHg (the rig's 107 mmHg pre-stretch).

Actuation, as the published DEA aortas do it: voltage on `lead` seconds before the start
of ejection (the tube softens and expands, taking up blood from the root, which lowers
end-diastolic and systolic pressure), off `lag` seconds after its end (it recoils and
returns that volume in early diastole); quintic ramps of `rise` and `fall` seconds to
and from `amplitude` volts. The run is sampled as on the rig: 1 kHz, the amplifier's
zero-order hold, range and gain, the breakdown guard, fixed-step RODAS4 between samples.

Per beat (`beat_metrics`): the volume the tube displaces (peak of its volume over the
inactive tube's), the electrical energy delivered ($\\int \\max(u i, 0)\\,dt$: an
amplifier that does not recover charge), systolic, end-diastolic (at the start of
ejection) and early-diastolic (mean over the first 100 ms after ejection) aortic
pressures, and the heart's external work $\\int P_{ao} Q_v\\,dt$ — each against the
same circulation with the tube inactive (u = 0).

The circulation and the coupled run (`_circulation`); a beat's metrics, the timing's
optimisation and the study (`_study`).
"""

from ._circulation import PUBLISHED as PUBLISHED
from ._circulation import Activation as Activation
from ._circulation import Heart as Heart
from ._circulation import HeartRun as HeartRun
from ._circulation import Windkessel as Windkessel
from ._circulation import aortic_pressure as aortic_pressure
from ._circulation import coupled_vector_field as coupled_vector_field
from ._circulation import initial_state as initial_state
from ._circulation import simulate_heartbeat as simulate_heartbeat
from ._study import TimingBounds as TimingBounds
from ._study import beat_metrics as beat_metrics
from ._study import beat_quantities as beat_quantities
from ._study import heartbeat_study as heartbeat_study
from ._study import optimise_timing as optimise_timing
from ._study import save_heartbeat_csv as save_heartbeat_csv
