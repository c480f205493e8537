import jaxdea

MMHG = jaxdea.units.MMHG
P_PRESTRETCH = 107.4 * MMHG
TUBE = jaxdea.Tube()
PARAM_NAMES = ("K1", "C1", "C2", "C3", "eta0", "k", "eta", "eps_r", "rho_s", "rho_p")
