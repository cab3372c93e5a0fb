"""A lab's recording of a plan, simulated: the files a lab has after running a plan on its
turntable, for ``sysid label``, ``sysid calibrate LOG --plan``, ``sysid report`` and the docs
(docs/lab-runs.md).

The run departs from the plan as real runs do: every dwell 0.8 to 1.3 times as long as planned,
step 7 never run, step 2 run again after a move away and back, an unplanned dwell at an
attitude of no step, sample-time jitter of 0.1 ms; the IMU stamps its samples with Unix time,
the table controller logs at 50 Hz on a clock of its own (``--table-offset-s`` ahead).

    python examples/lab_run.py --out-dir try/lab

Writes ``imu.csv`` (t, ax, ay, az in m/s^2, gx, gy, gz in rad/s: the mean over each sample),
``table.csv`` (t_s, outer_deg, middle_deg, inner_deg, outer_rate_dps), ``rig.json`` (the
rig's sidecar: no plan; noise densities and bias random walks stated) and ``truth.json`` (the
simulated IMU, for comparison).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

import numpy as np

from sysid.io.atomic import atomic_write_text, output_dir
from sysid.io.exports import ACCEL_RANDOM_WALK_KEY, GYRO_RANDOM_WALK_KEY
from sysid.io.logs import write_log
from sysid.io.session import meta_to_dict
from sysid.model.plans import Plan, Step, load_plan
from sysid.stream.simulate import NoiseSpec, paper2018_simulator

#: An attitude no step of paper2018 holds.
UNPLANNED = Step("static", alpha_deg=45.0, beta_deg=17.0, gamma_deg=0.0)
UNIX_START_S = 1.7e9


def as_run(plan: Plan, rng: np.random.Generator) -> Plan:
    """``plan`` as the lab ran it (module docstring)."""
    steps = list(plan.steps)
    steps.insert(2, replace(UNPLANNED, dwell_s=1.0))  # away and back ...
    steps.insert(3, plan.steps[1])  # ... to run step 2 again
    del steps[steps.index(plan.steps[6])]
    steps.insert(steps.index(plan.steps[3]) + 1, UNPLANNED)
    steps = [replace(s, dwell_s=s.dwell_s * rng.uniform(0.8, 1.3)) if s.mode == "static"
             and s.dwell_s > 1.0 else s for s in steps]
    return Plan(f"{plan.name} as run", tuple(steps))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plan", default="paper2018", help="the plan the lab ran")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--table-offset-s", type=float, default=3.217,
                   help="the table controller's clock minus the IMU's, after the IMU's Unix "
                   "origin is removed")
    p.add_argument("--out-dir", default="lab", help="where the files go")
    args = p.parse_args(argv)
    out = output_dir(args.out_dir)
    rng = np.random.default_rng(args.seed)
    g = 9.80619776937321
    noise = NoiseSpec.position_sigma(1e-5, 10.0, 0.01, 36.0, g, sample_jitter_s=1e-4)
    sim = paper2018_simulator(rng, plan=as_run(load_plan(args.plan), rng), noise=noise)
    chunk = sim.run()
    dt = np.diff(chunk.t_s, prepend=0.0)[:, None]
    meta = sim.meta
    rates = np.column_stack([
        chunk.acc / (dt * meta.scale.accel_pulses_per_mps2_s(meta.gravity_mps2)),
        chunk.gyro / (dt * meta.scale.gyro_pulses_per_rad())])
    write_log(out / "imu.csv", chunk.t_s + UNIX_START_S, rates, ",", "t,ax,ay,az,gx,gy,gz")
    k = slice(1, None, 2)
    write_log(out / "table.csv", chunk.t_s[k] + args.table_offset_s,
              np.column_stack([chunk.outer_deg[k], chunk.middle_deg[k], chunk.inner_deg[k],
                               chunk.outer_rate_dps[k]]), ",",
              "t_s,outer_deg,middle_deg,inner_deg,outer_rate_dps")
    rig = meta_to_dict(replace(meta, plan=None, description="unit SN-0042 on table T3"))
    rig.pop("simulator")
    rig.update({ACCEL_RANDOM_WALK_KEY: 1e-5, GYRO_RANDOM_WALK_KEY: 1e-8})
    atomic_write_text(out / "rig.json", json.dumps(rig, indent=2) + "\n")
    atomic_write_text(out / "truth.json",
                      json.dumps(sim.truth_calibration().to_document(), indent=2) + "\n")
    print(f"simulated {len(sim.plan.steps)} steps as run ({len(chunk)} samples); wrote "
          f"{out / 'imu.csv'}, {out / 'table.csv'}, {out / 'rig.json'}, {out / 'truth.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
