"""Which parameters a log determines: the names ``--fix`` accepts, the plausible bounds of
their sigmas, and the refusal of a fit the data do not determine.

A fit is refused (``UndeterminedError``, one line naming the parameters and the reason) when it
has no spare degree of freedom (observations <= free parameters), or when a parameter's
one-sigma exceeds its plausible bound in ``SIGMA_BOUNDS``: such a value is whatever the noise
made it (six axis-aligned poses leave the accelerometer misalignment to second order). Fixing
parameters (``--fix NAME=VALUE``) removes them from the fit and the document records it.

Names (values in the fit's units: the triad's entries, SI, rad):
``accel.scale_factor_error[.x|.y|.z]``, ``accel.misalignment[.yx|.zx|.zy]``,
``accel.bias[.x|.y|.z]``; ``gyro.misalignment`` (the six off-diagonal entries of the gyro
matrix M, entries ``.xy .xz .yx .yz .zx .zy``), ``gyro.bias[.x|.y|.z]``,
``gyro.g_sensitivity`` (all nine entries; 0 = no g-sensitivity).
"""

from __future__ import annotations

import math

import numpy as np

from sysid.model.errors import CalibrationError

AXES = "xyz"
MIS_KEYS = ("yx", "zx", "zy")
#: parameter name -> (sensor, index in the sensor's parameter vector)
#: accel vector: [dK (3), misalignment yx zx zy (3), bias (3)] (``TriadModel.to_vector``);
#: gyro vector: [vec(M - I) row-major (9), bias (3), vec(G) row-major (9), heading].
PARAMS: dict[str, tuple[str, int]] = {
    **{f"accel.scale_factor_error.{a}": ("accel", i) for i, a in enumerate(AXES)},
    **{f"accel.misalignment.{k}": ("accel", 3 + i) for i, k in enumerate(MIS_KEYS)},
    **{f"accel.bias.{a}": ("accel", 6 + i) for i, a in enumerate(AXES)},
    **{f"gyro.matrix.{AXES[r]}{AXES[c]}": ("gyro", 3 * r + c) for r in range(3)
       for c in range(3)},
    **{f"gyro.bias.{a}": ("gyro", 9 + i) for i, a in enumerate(AXES)},
    **{f"gyro.g_sensitivity.{AXES[r]}{AXES[c]}": ("gyro", 12 + 3 * r + c) for r in range(3)
       for c in range(3)},
}
#: group names: every parameter whose name starts with the group's prefix
GROUPS = {"accel.scale_factor_error": "accel.scale_factor_error.",
          "accel.misalignment": "accel.misalignment.", "accel.bias": "accel.bias.",
          "gyro.bias": "gyro.bias.", "gyro.g_sensitivity": "gyro.g_sensitivity."}
GYRO_MISALIGNMENT = [f"gyro.matrix.{a}{b}" for a in AXES for b in AXES if a != b]
#: Plausible one-sigma bounds (prefix -> bound, the fit's units): beyond them the data do not
#: determine the parameter.
SIGMA_BOUNDS = {"accel.scale_factor_error": 0.01, "accel.misalignment": 0.01,
                "accel.bias": 0.05, "gyro.matrix": 0.01, "gyro.bias": 0.01,
                "gyro.g_sensitivity": 0.002}


class UndeterminedError(CalibrationError):
    """The data do not determine the asked-for parameters; the message names them."""


def parse_fixes(items: list[str] | None) -> dict[str, float]:
    """``NAME=VALUE`` strings -> {parameter: value}, groups expanded (module docstring)."""
    out: dict[str, float] = {}
    for item in items or []:
        name, eq, value = item.partition("=")
        name = name.strip()
        try:
            v = float(value)
        except ValueError:
            raise UndeterminedError(f"--fix {item!r}: expected NAME=VALUE with a number") \
                from None
        if not eq:
            raise UndeterminedError(f"--fix {item!r}: expected NAME=VALUE")
        if not math.isfinite(v):
            raise UndeterminedError(f"--fix {item!r}: the value must be a finite number")
        if name.split(".")[1:2] == ["scale_factor_error"] and v <= -1.0:
            raise UndeterminedError(f"--fix {item!r}: a scale-factor error must be above -1 "
                                    "(a positive scale)")
        if name == "gyro.misalignment":
            names = GYRO_MISALIGNMENT
        elif name in GROUPS:
            names = [k for k in PARAMS if k.startswith(GROUPS[name])]
        elif name in PARAMS:
            names = [name]
        else:
            raise UndeterminedError(f"--fix {name!r}: unknown parameter; use one of "
                                    f"{', '.join([*GROUPS, 'gyro.misalignment'])} or an entry "
                                    "such as accel.misalignment.yx")
        out.update(dict.fromkeys(names, v))
    return out


def fixed_indices(fixes: dict[str, float], sensor: str) -> dict[int, float]:
    """{index in the sensor's vector: value} of the fixed parameters of one sensor."""
    return {PARAMS[k][1]: v for k, v in fixes.items() if PARAMS[k][0] == sensor}


def names_of(sensor: str) -> dict[int, str]:
    return {i: k for k, (s, i) in PARAMS.items() if s == sensor}


def check_determined(sensor: str, free: np.ndarray, sigma: np.ndarray, n_obs: int,
                     hint: str) -> None:
    """Refuse (``UndeterminedError``) a fit of ``sensor`` with free parameter indices
    ``free`` and their sigmas (same order) from n_obs observations; hint: what to fix."""
    names = names_of(sensor)
    if n_obs <= len(free):
        raise UndeterminedError(f"{sensor}: {n_obs} observations for {len(free)} free "
                                "parameters: no spare degree of freedom, the parameters are not "
                                f"determined; {hint}")
    bad = []
    for i, s in zip(free, sigma, strict=True):
        name = names[int(i)]
        bound = next(b for p, b in SIGMA_BOUNDS.items() if name.startswith(p))
        if not np.isfinite(s) or s > bound:
            bad.append(f"{name} (sigma {s:.2g} > {bound:g})")
    if bad:
        raise UndeterminedError(f"{sensor}: not determined by the data: {', '.join(bad)}; "
                                f"{hint}")


__all__ = ["GYRO_MISALIGNMENT", "PARAMS", "SIGMA_BOUNDS", "UndeterminedError",
           "check_determined", "fixed_indices", "names_of", "parse_fixes"]
