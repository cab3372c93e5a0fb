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
    p.add_argument("--verbose", "-v", action="store_true",
                   help="also print the table of every parameter (it is in the .compare.md)")
    p.set_defaults(entry="sysid.cli.demo:run")


def run_demo(out_dir: Path, seed: int = 0, verbose: bool = False) -> int:
    import numpy as np

    from sysid.analysis.compare import run_compare
    from sysid.cli.compare import print_result, rerun_factory
    from sysid.cli.output import Outputs
    from sysid.io.atomic import output_dir
    from sysid.io.session import write_session
    from sysid.stream.simulate import paper2018_simulator

    out_dir = output_dir(out_dir)
    outputs = Outputs()
    session, rrd = out_dir / "paper2018.csv", out_dir / "paper2018.rrd"
    for path in (session, rrd, *(out_dir / f"paper2018.compare.{x}" for x in ("md", "csv",
                                                                               "png"))):
        outputs.check(path)
    sim = paper2018_simulator(np.random.default_rng(seed))
    truth = sim.truth_calibration(seed=seed, plan=sim.plan.name)
    t0 = time.perf_counter()
    write_session(session, sim.meta, sim.chunks(), truth=truth.to_document())
    print(f"simulated the paper's session (plan paper2018, seed {seed}) in "
          f"{time.perf_counter() - t0:.2f} s: {outputs.said(session)}")
    result = run_compare(session, observe=rerun_factory(str(rrd)))
    result.write(out_dir)
    print_result(result, outputs, verbose, str(rrd))
    print(f"open the rerun log: sysid review {rrd}  (or rerun {rrd})")
    return 0


def run(args: argparse.Namespace) -> int:
    return run_demo(Path(args.out_dir), args.seed, args.verbose)
