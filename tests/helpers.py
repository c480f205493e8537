import jaxdea

MMHG = jaxdea.units.MMHG
P_PRESTRETCH = 107.4 * MMHG
TUBE = jaxdea.Tube()
