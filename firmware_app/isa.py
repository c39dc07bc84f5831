"""International Standard Atmosphere, troposphere (ICAO Doc 7488; valid below 11 km)."""

from __future__ import annotations

SEA_LEVEL_PA = 101_325.0
T0_K = 288.15
LAPSE_K_M = 0.0065
# g·M/(R·L) for dry air: 9.80665 · 0.0289644 / (8.3144598 · 0.0065)
_EXP = 5.255876


def pressure_pa(alt_m: float, sea_level_pa: float = SEA_LEVEL_PA) -> float:
    return sea_level_pa * (1.0 - LAPSE_K_M * alt_m / T0_K) ** _EXP


def altitude_m(p_pa: float, sea_level_pa: float = SEA_LEVEL_PA) -> float:
    return T0_K / LAPSE_K_M * (1.0 - (p_pa / sea_level_pa) ** (1.0 / _EXP))


def temperature_c(alt_m: float) -> float:
    return T0_K - LAPSE_K_M * alt_m - 273.15
