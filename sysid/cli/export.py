"""``sysid export``: a calibration document in the form Kalibr, OpenVINS, IMU-TK or imucal
reads (sysid.io.exports)."""

from __future__ import annotations

import argparse
from pathlib import Path

#: Default output name per format, after the document's stem. Its keys are the formats the
#: parser offers (a test checks they are ``sysid.io.exports.FORMATS``): building the parser
#: must not import numpy.
SUFFIXES = {"kalibr": ".kalibr.yaml", "openvins": ".openvins.yaml", "imutk": "",
            "imucal": ".imucal.json"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write a calibration for Kalibr, OpenVINS, IMU-TK or "
                       "imucal")
    p.add_argument("calibration", help="sysid-calibration/1 document (CAL.json)")
    p.add_argument("--format", required=True, choices=list(SUFFIXES), help="the target tool")
    p.add_argument("--out", default=None, help="output file (imutk: the prefix of "
                   "PREFIX_acc.calib and PREFIX_gyro.calib); default CAL.<format suffix> in the "
                   "working folder")
    p.add_argument("--raw", default="auto", choices=["auto", "si", "counts"],
                   help="unit of the raw samples the exported model takes: auto = counts for "
                   "imutk and imucal when the document has the raw-count model, else SI")
    p.add_argument("--noise", default=None, metavar="FILE",
                   help="sysid-noise/1 document (sysid noise) for the kalibr and openvins noise "
                   "figures; default: the calibration's diagnostics.allan_noise")
    p.add_argument("--sidecar", default=None, metavar="NAME.json",
                   help="a session's sidecar whose noise densities and bias random walks the "
                   "kalibr and openvins files get (default, when the document has no "
                   "diagnostics.allan_noise: the sidecar of the session it was calibrated "
                   "from, diagnostics.session)")
    p.add_argument("--rate", type=float, default=None,
                   help="update rate, Hz (default: the noise document's sample rate)")
    p.add_argument("--topic", default="/imu0", help="ROS topic written into kalibr / openvins")
    p.add_argument("--g-sensitivity", default="keep", choices=["keep", "drop"],
                   help="keep the gyro g-sensitivity of the document (imutk has none)")
    p.set_defaults(entry="sysid.cli.export:run")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from sysid.cli.output import Outputs
    from sysid.io.atomic import atomic_write_text
    from sysid.io.exports import (
        NOISE_FORMAT,
        RawModel,
        imucal_text,
        noise_figures,
        read_json,
        read_noise_document,
        sidecar_noise,
        write_imucal,
        write_imutk,
        write_kalibr,
        write_openvins,
    )
    from sysid.model.errors import CalibrationFormatError

    src = Path(args.calibration)
    doc = read_json(src, "calibration document")
    unit = args.raw
    if unit == "auto" and args.format in ("kalibr", "openvins"):
        unit = "si"
    model = RawModel.from_document(doc, unit, str(src))
    if args.g_sensitivity == "drop":
        model = model.without_g_sensitivity()
    stem = src.name.removesuffix(".json")
    out = Path(args.out) if args.out else Path(stem + SUFFIXES[args.format])
    written: list[Path] = []
    outputs = Outputs()
    for path in ([Path(f"{out}_acc.calib"), Path(f"{out}_gyro.calib")] if args.format == "imutk"
                 else [out]):
        outputs.check(path)
    if args.format in ("kalibr", "openvins"):
        allan = doc.get("diagnostics", {}).get("allan_noise")
        side = _sidecar_of(src, doc, args.sidecar)
        if args.noise:
            noise = noise_figures(read_noise_document(args.noise), args.noise)
        elif isinstance(allan, dict) and allan.get("format") == NOISE_FORMAT:
            noise = noise_figures(allan, f"{src} diagnostics.allan_noise")
        elif side is not None:
            from sysid.io.session import read_sidecar

            noise = sidecar_noise(read_sidecar(side), str(side))
        else:
            raise CalibrationFormatError(f"{src}: no noise figures in the document: run "
                                         "sysid noise LOG --cal CAL.json, or pass --noise "
                                         "FILE (or --sidecar NAME.json stating the densities)")
        if args.rate is not None:
            noise = replace(noise, update_rate_hz=args.rate)
        write = write_kalibr if args.format == "kalibr" else write_openvins
        atomic_write_text(out, write(model, noise, args.topic))
        written.append(out)
    elif args.format == "imutk":
        acc, gyr = write_imutk(model)
        prefix = str(out)
        for name, text in ((f"{prefix}_acc.calib", acc), (f"{prefix}_gyro.calib", gyr)):
            atomic_write_text(name, text)
            written.append(Path(name))
    else:
        atomic_write_text(out, imucal_text(write_imucal(model)))
        written.append(out)
    ua, ug = model.unit_names
    print(f"{args.format}: raw {ua} (accel), {ug} (gyro); frame: sysid body frame b; wrote "
          + outputs.said(*written))
    return 0


def _sidecar_of(src: Path, doc: dict, given: str | None) -> Path | None:
    """The sidecar named by --sidecar, else that of the session the document names
    (diagnostics.session, as given on the command line or beside the document), if found."""
    from sysid.io.session import sidecar_path

    if given is not None:
        return Path(given)
    session = doc.get("diagnostics", {}).get("session")
    if not isinstance(session, str) or session in ("-",) or "://" in session:
        return None
    for p in (Path(session), src.parent / Path(session).name):
        if sidecar_path(p).is_file():
            return sidecar_path(p)
    return None
