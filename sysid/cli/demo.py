"""``sysid demo``: simulate the paper's session, calibrate it every way, print the comparison
and write a rerun log of the convergence."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="simulate the paper's session, calibrate it every way, "
                       "print the comparison, write a rerun log")
    p.add_argument("--out-dir", default="demo", help="where the files go")
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulation")
    p.set_defaults(entry="sysid.cli.demo:run")


def run_demo(out_dir: Path, seed: int = 0) -> int:
    import numpy as np

    from sysid.analysis.compare import run_compare
    from sysid.cli.compare import print_result, rerun_factory
    from sysid.io.atomic import output_dir
    from sysid.io.calibration import Calibration
    from sysid.io.session import write_session
    from sysid.stream.simulate import paper2018_simulator

    out_dir = output_dir(out_dir)
    session = out_dir / "paper2018.csv"
    sim = paper2018_simulator(np.random.default_rng(seed))
    e = sim.turntable.errors
    truth = Calibration.from_truth(sim.truth, sim.meta.gravity_mps2, (e.tilt_x0, e.tilt_y0),
                                   seed=seed, plan=sim.plan.name)
    t0 = time.perf_counter()
    write_session(session, sim.meta, sim.chunks(), truth=truth.to_document())
    print(f"simulated the paper2018 session (seed {seed}): {session} "
          f"({time.perf_counter() - t0:.2f} s)")
    rrd = out_dir / "paper2018.rrd"
    print_result(run_compare(session, methods=None, out_dir=out_dir,
                             observe=rerun_factory(str(rrd))))
    print(f"\nrerun log: {rrd}  (open it with `sysid review {rrd}` or `rerun {rrd}`)")
    return 0


def run(args: argparse.Namespace) -> int:
    return run_demo(Path(args.out_dir), args.seed)
