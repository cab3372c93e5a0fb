"""``sysid import``: IMU-TK ``.calib`` files or an imucal JSON into sysid-calibration/1."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import", help="read an IMU-TK or imucal calibration into "
                       "sysid-calibration/1")
    p.add_argument("files", nargs="+", help="ACC.calib GYRO.calib (IMU-TK) or FILE.json "
                   "(imucal)")
    p.add_argument("--out", default=None, help="calibration document (default: the first "
                   "file's name with .imported.json, in the working folder)")
    p.add_argument("--raw", default="counts", choices=["si", "counts"],
                   help="IMU-TK only: the unit of the raw samples it was calibrated on (its "
                   "files do not say); imucal states it (from_acc_unit, from_gyr_unit)")
    p.add_argument("--gravity", type=float, default=9.80665,
                   help="local gravity, m/s^2, the unit of the document's bias_g")
    p.set_defaults(entry="sysid.cli.import_:run")


def run(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from sysid.cli.output import Outputs, here
    from sysid.io.atomic import atomic_write_text
    from sysid.io.exports import read_imucal, read_imutk, read_json
    from sysid.model.errors import CalibrationFormatError
    from sysid.model.frames import log_so3

    paths = [Path(f) for f in args.files]
    for p in paths:
        if not p.is_file():
            raise CalibrationFormatError(f"{p}: no such file")
    if len(paths) == 2:
        model, C = read_imutk(paths[0].read_text(), paths[1].read_text(), args.raw,
                              args.gravity, (str(paths[0]), str(paths[1])))
        tool = "imutk"
    elif len(paths) == 1 and paths[0].suffix == ".json":
        model, C = read_imucal(read_json(paths[0], "imucal file"), args.gravity, str(paths[0]))
        tool = "imucal"
    else:
        raise CalibrationFormatError("import takes two IMU-TK files (ACC.calib GYRO.calib) or "
                                     "one imucal FILE.json")
    diag = {"imported_from": [str(p) for p in paths], "tool": tool,
            "C_b_tool": C.tolist(), "C_b_tool_rotvec_rad": log_so3(C).tolist()}
    doc = model.to_document(f"import:{tool}", diag)
    outputs = Outputs()
    out = outputs.check(args.out or here(paths[0], ".imported.json"))
    atomic_write_text(out, json.dumps(doc, indent=2, allow_nan=False) + "\n")
    angle = float(np.degrees(np.linalg.norm(log_so3(C))))
    print(f"{tool}: raw {model.unit}; the tool's frame is {angle:.4f} deg from sysid's body "
          f"frame b (C_b_tool in diagnostics); wrote {outputs.said(out)}")
    return 0
