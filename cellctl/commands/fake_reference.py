"""`cellctl fake reference-beads --out DIR`: reference beads through the simulated camera.

What a cell engineer prints and measures before `cellctl calibrate beads`, made in the
simulated cell: single straight beads of the cell's material on the bare plate (and with
--walls, two-layer single-bead walls, whose top bead chooses the camera's smear), one depth
frame each from the print pose through the configured fake camera (`camera.fake.sensor`:
model or stereo, `--set` to choose), and REFERENCE.yaml with each bead's width and height as
laid, as calipers would read them. Then:

    cellctl fake reference-beads --out ref/
    cellctl calibrate plane ref/plate.npz --out PLANE.yaml
    cellctl calibrate beads ref/REFERENCE.yaml --config PLANE.yaml --out CAL.yaml
    cellctl simulate --config PLANE.yaml --config CAL.yaml

ref/plate.npz is a frame of the bare plate from the print pose: the plane calibration puts
the plate where the robot's path does, which the layer-to-layer correction needs (the
simulated D405 reads it 0.03 mm low without it). (cellctl.evaluation.reference_beads;
benchmarks/sim_cell_calibrated.py runs the four.)
"""

from __future__ import annotations

import argparse
import sys

from cellctl.config import Settings


def register_reference(fake_sub: argparse._SubParsersAction, parent: argparse.ArgumentParser
                       ) -> None:
    """Add `reference-beads` to the `cellctl fake` subcommands."""
    r = fake_sub.add_parser("reference-beads", parents=[parent],
                            help="reference beads through the simulated camera, for "
                            "`cellctl calibrate beads`", description=__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("--out", metavar="DIR", required=True,
                   help="where the frames and REFERENCE.yaml go (created if missing)")
    r.add_argument("--count", type=int, default=12, help="beads (3 to 50; default 12)")
    r.add_argument("--seed", type=int, default=7, help="the beads' sizes and patches (default 7)")
    r.add_argument("--walls", type=int, default=0, help="two-layer single-bead walls besides "
                   "(0, or 3 to 50; default 0): they choose the camera's smear_px")
    r.set_defaults(handler=run_reference)


def run_reference(args: argparse.Namespace, settings: Settings) -> int:
    from cellctl.evaluation.reference_beads import (
        PLATE_FRAME,
        reference_beads,
        reference_walls,
        write_reference,
    )

    if not 3 <= args.count <= 50:
        print(f"cellctl: --count {args.count}: allowed 3 to 50 (a calibration needs at least 3)",
              file=sys.stderr)
        return 2
    if args.walls and not 3 <= args.walls <= 50:
        print(f"cellctl: --walls {args.walls}: allowed 0, or 3 to 50 (choosing the smear needs "
              "at least 3)", file=sys.stderr)
        return 2
    if settings.camera.driver != "fake":
        print(f"cellctl: fake reference-beads renders through the fake camera; camera.driver is "
              f"{settings.camera.driver!r} (use frames of real beads with `cellctl calibrate "
              "beads`)", file=sys.stderr)
        return 2
    try:
        beads = reference_beads(args.count, args.seed) + (
            reference_walls(args.walls, args.seed + 1) if args.walls else [])
        path = write_reference(settings.camera, beads, args.out)
    except OSError as exc:
        print(f"cellctl: --out {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"# wrote {args.count} reference beads and {args.walls} walls "
          f"({settings.camera.model}, camera.fake.sensor: {settings.camera.fake.sensor}) and "
          f"{path}")
    plate = path.parent / PLATE_FRAME
    print(f"# and {plate}, the bare plate")
    print(f"# next: cellctl calibrate plane {plate} --out PLANE.yaml")
    print(f"#       cellctl calibrate beads {path} --config PLANE.yaml --out CAL.yaml")
    return 0
