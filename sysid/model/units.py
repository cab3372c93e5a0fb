"""Named unit conversion constants. Inside the toolkit everything is SI (m/s^2, rad/s, rad, s);
these constants appear only where values enter or leave (documents, tables, CLI flags).

Multiply to go to SI, divide to come back: ``rate_radps = rate_dph * DEG_PER_H``.
"""

import math

DEG = math.pi / 180.0  #: one degree in rad
ARCMIN = DEG / 60.0  #: one arc minute in rad
ARCSEC = DEG / 3600.0  #: one arc second in rad
HOUR = 3600.0  #: one hour in s
DEG_PER_H = DEG / HOUR  #: one deg/h in rad/s
DEG_PER_S = DEG  #: one deg/s in rad/s
ARCSEC_PER_S = ARCSEC  #: one arcsec/s in rad/s (numerically equal to one deg/h)
MICRO_G_FRACTION = 1e-6  #: one micro-g as a fraction of the local g
MILLI_G_FRACTION = 1e-3  #: one milli-g as a fraction of the local g

EARTH_RATE_RADPS = 7.292115e-5  #: WGS-84 Earth rotation rate, rad/s
