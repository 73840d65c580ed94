#!/usr/bin/env python3
"""A bed file from a run's cylinders.csv: the rows of its last time as x, y, diameter [m] (full precision), the
file a case's ``solids.cylinders: [{file: ...}]`` starts from (taichi_mps.geometry.read_bed_file reads either).

    python -m tools.bed_file out/bedload_bed/cylinders.csv cases/beds/channel_bed.csv
"""
from __future__ import annotations

import argparse
import sys


def write_bed_file(path, disks) -> None:
    """Disks (n, 3) [x, y, radius] as a bed file: x, y, diameter [m] at full precision."""
    with open(path, "w") as f:
        f.write("x,y,diameter\n")
        for x, y, r in disks:
            f.write(f"{float(x)!r},{float(y)!r},{float(2.0 * r)!r}\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cylinders", help="a run's cylinders.csv (or any bed file)")
    ap.add_argument("out", help="the bed file to write (x, y, diameter)")
    args = ap.parse_args(argv)
    from taichi_mps.geometry import read_bed_file

    try:
        disks = read_bed_file(args.cylinders)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    write_bed_file(args.out, disks)
    print(f"{args.out}: {len(disks)} grains")
    return 0


if __name__ == "__main__":
    sys.exit(main())
