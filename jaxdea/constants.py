"""Physical constants and the paper's reference values, in SI units. Every module of
jaxdea takes them from here."""

MMHG = 133.322387415
"""1 mmHg in Pa (the conventional value: 13.5951 g/cm³ of mercury at standard gravity)."""

ML = 1e-6
"""1 mL in m³."""

P_ATM = 101_325.0
"""The atmosphere [Pa] the syringe's gas law and the virtual rig assume."""

BREAKDOWN_FIELD = 80e6
"""The film's dielectric breakdown strength [V/m]: 80 kV/mm, Wacker Elastosil Film 2030
data sheet."""

PAPER_CQ = 2.9973e-7
"""The paper's tuned IDA-PBC gain $C_Q$ [F] (its section 4)."""

PAPER_DELTA = 9.3064e4
"""The paper's tuned IDA-PBC gain $\\delta$ [Ω] (its section 4)."""
