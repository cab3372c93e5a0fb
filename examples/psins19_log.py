"""PSINS's 19-position sequence as an unlabelled log, simulated: the files for
``sysid calibrate-log`` and its systematic methods (docs/calibrate-log.md).

The simulator's ``psins19`` preset (``sysid simulate --preset psins19``: PSINS's ``imuclbt``
errors, lat 34 N, 100 Hz, ARW 0.001 deg/sqrt(h), VRW 10 ug/sqrt(Hz), 988 s), the labels
dropped:

    python examples/psins19_log.py --out-dir try/psins19

Writes ``acc.txt`` (t ax ay az, m/s^2) and ``gyro.txt`` (t gx gy gz, rad/s), each row the
mean over its sample interval, and ``truth.cal.json`` (the simulated IMU as a calibration
document, for comparison); prints the site's gravity to give ``--gravity``.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from sysid.fieldlogs.simulate import SimulatedLog, unlabelled_log
from sysid.io.atomic import output_dir
from sysid.io.calibration import Calibration
from sysid.io.logs import write_log
from sysid.stream.simulate import psins19_simulator


def psins19_log(seed: int) -> SimulatedLog:
    """The unlabelled 19-position log of seed ``seed``."""
    return unlabelled_log(psins19_simulator(np.random.default_rng(seed)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out-dir", default="psins19", help="output folder (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default %(default)s)")
    args = p.parse_args(argv)
    out = output_dir(args.out_dir)
    log = psins19_log(args.seed)
    write_log(out / "acc.txt", log.t_s, log.acc / log.accel_scale)
    write_log(out / "gyro.txt", log.t_s, log.gyro / log.gyro_scale)
    Calibration.from_truth(log.sim.truth, log.sim.g).save(out / "truth.cal.json")
    print(f"{len(log.t_s)} samples over {log.t_s[-1]:.2f} s at "
          f"latitude {log.sim.config.latitude_deg:g} deg; gravity {log.sim.g!r} m/s^2; wrote "
          f"{out / 'acc.txt'}, {out / 'gyro.txt'}, {out / 'truth.cal.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
