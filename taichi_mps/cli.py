"""Command line: ``taichi-mps run CASE.yaml``, ``taichi-mps validate CASE.yaml``, ``taichi-mps frames RUN_DIR``,
``taichi-mps report RUN_DIR ... -o REPORT_DIR``, ``taichi-mps bedload RUN_DIR``, ``taichi-mps sweep GRID.yaml``,
``taichi-mps stability``, ``taichi-mps --version``.

Exit codes: 0 done, 1 the run failed (diverged; for ``sweep``: a case failed), 2 bad input (case, override,
checkpoint, output folder, grid file, a missing optional extra), 3 the output could not be written (permissions,
disk full), 130 interrupted.
"""
from __future__ import annotations

import argparse
import sys

from . import __version__
from .config import ConfigError, dump_case, load_case

EXIT_CODES = """exit codes:
  0    done
  1    the run diverged (the log names the time, the figure and the key to change); sweep: some case failed
  2    bad input: case file, --set, checkpoint, output folder (taken or held by a running run), grid file,
       a missing optional extra; nothing is written
  3    the output could not be written (permissions, disk full); checkpoints already written stay valid
  130  interrupted (Ctrl-C, SIGTERM, SIGHUP); in the time loop the state is saved (continue with --restart)
"""

EPILOG = """examples:
  taichi-mps validate cases/dam_break.yaml                        # check a case, run nothing
  taichi-mps run cases/dam_break.yaml -o out/db                   # run it
  taichi-mps run cases/dam_break.yaml -o out/db_std --set mps.scheme=standard --set time.end=0.5
  taichi-mps report out/db out/db_std -o out/compare              # figures and a table comparing runs
  taichi-mps frames out/db --color-by velocity                    # re-render the frames of a run
  taichi-mps frames out/bed --color-cylinders-by size             # grains coloured by their diameter
  taichi-mps bedload out/bed --from 0.5                           # bed level, transport rate, profiles of grains
  taichi-mps sweep cases/sweeps/tiny.yaml                          # a grid of cases (extra: sweep)
  taichi-mps stability --quick                                    # the stability map, a small subset
  taichi-mps COMMAND --help                                       # the options of one command

""" + EXIT_CODES + """
docs: README.md, docs/cli.md (commands, output folder), docs/case-file.md (every key of a case)
"""

RUN_EPILOG = """examples:
  taichi-mps run cases/dam_break.yaml                             # into output.dir of the case
  taichi-mps run cases/dam_break.yaml -o out/db --set time.end=0.5 --set mps.scheme=standard
  taichi-mps run cases/dam_break_cylinders.yaml -o out/two_fluid --set coupling.model=two_fluid
  taichi-mps run cases/dam_break.yaml --restart out/db/checkpoints/checkpoint_step000001234.npz
                                                                  # continue a run from its checkpoint
  taichi-mps run cases/dam_break.yaml -o out/db --overwrite       # replace that folder's earlier run

""" + EXIT_CODES


def _parser() -> argparse.ArgumentParser:
    raw = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(prog="taichi-mps", description="MPS (CMPS-HS) + DEM solid-liquid simulator",
                                epilog=EPILOG, formatter_class=raw)
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("case", help="YAML case file")
    common.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a case key, e.g. --set mps.scheme=standard --set time.end=0.5")
    common.add_argument("--arch", choices=["cpu", "cuda", "vulkan"], help="override backend.arch")
    common.add_argument("--threads", type=int, help="override backend.threads (CPU)")
    run = sub.add_parser("run", parents=[common], help="run a case", description="Run a case.",
                         epilog=RUN_EPILOG, formatter_class=raw)
    run.add_argument("-o", "--output", help="output folder (default: output.dir of the case)")
    run.add_argument("--restart", metavar="CHECKPOINT", help="continue from a checkpoint .npz")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--overwrite", action="store_true",
                     help="clear an output folder that holds another run (or, on a restart from an older "
                          "checkpoint of the same run, drop that run's output after the checkpoint)")
    val = sub.add_parser("validate", parents=[common], help="check a case without running it")
    val.add_argument("--print", action="store_true", help="print the resolved case")
    _add_frames_parser(sub)
    rep = sub.add_parser("report", help="figures, plots and a table comparing finished runs")
    rep.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="output folders of runs")
    rep.add_argument("-o", "--output", required=True, metavar="REPORT_DIR", help="folder for report.md and PNGs")
    rep.add_argument("--color-by", default="velocity", choices=["velocity", "pressure", "number_density"],
                     help="field that colours the liquid in snapshots.png (default velocity)")
    rep.add_argument("--times", default="0.1,0.3,0.5", help="snapshot times [s], comma-separated (default 0.1,0.3,0.5)")
    _add_bedload_parser(sub)
    _add_study_parsers(sub)
    return p


BEDLOAD_EPILOG = """examples:
  taichi-mps bedload out/bed                                      # -> out/bed/bedload/
  taichi-mps bedload out/bed --from 0.5 --section 0.1 --dz 0.001 -o out/bed_load

writes bedload.csv (per output time: t, bed_level [m], q_velocity, q_section [m^2/s], section_area [m^2],
bed_solid_fraction, and where known surface_level [m], bed_shear_stress [Pa], q_star, theta),
bedload_profiles.csv (z [m], solid_fraction, grain_velocity [m/s], averaged over t >= --from) and bedload.png;
definitions: docs/cli.md ("Bed-load measurements")

exit codes: 0 done, 2 bad input (no run folder, no cylinders.csv, a bad option), 3 the output could not be written
"""


def _add_bedload_parser(sub) -> None:
    """``taichi-mps bedload RUN_DIR``: bed level, transport rate and profiles of a run's grains (io/bedload.py)."""
    bl = sub.add_parser("bedload", help="bed-load measurements of a run's grains: bed level, transport rate, profiles",
                        description="Bed-load measurements of a finished run's grains (cylinders.csv): the bed level, "
                                    "the transport rate per unit width from the grain velocities and through a "
                                    "section, the Einstein and Shields numbers, the solid fraction and grain "
                                    "velocity over depth.", epilog=BEDLOAD_EPILOG,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    bl.add_argument("run_dir", metavar="RUN_DIR", help="output folder of a run with grains")
    bl.add_argument("-o", "--output", metavar="OUTDIR", help="folder for the files (default RUN_DIR/bedload)")
    bl.add_argument("--from", dest="t_from", type=float, metavar="T",
                    help="start of the time averages [s] (default: the first output)")
    bl.add_argument("--section", type=float, metavar="X", help="section x_s for the flux [m] (default W/2)")
    bl.add_argument("--dz", type=float, metavar="DZ", help="slab height of the profiles [m] (default D/4)")
    bl.add_argument("--surface", type=float, metavar="H",
                    help="free-surface height h_s [m] for the bed shear (default: from the liquid particles)")


def _add_study_parsers(sub) -> None:
    """``taichi-mps sweep`` and ``taichi-mps stability`` (taichi_mps/studies/)."""
    from .studies import stability, sweep

    sw = sub.add_parser("sweep", help="run a grid of cases on dask.distributed, resumable (extra: sweep)",
                        description="Run a grid of cases (GRID.yaml), one process per case, on dask.distributed; "
                                    "resumable. Grid format: docs/report-and-sweep.md.",
                        epilog=sweep.EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sweep.add_arguments(sw)
    st = sub.add_parser("stability", help="the stability map: small scenes across the extremes, judged by invariants",
                        description=stability.__doc__.split("\n\n")[0] + " Scenes and axes: docs/stability.md.",
                        epilog=stability.EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    stability.add_arguments(st)


def _add_frames_parser(sub) -> None:
    """``taichi-mps frames RUN_DIR``: re-render a finished run's frames from its VTU series."""
    fr = sub.add_parser("frames", help="re-render the frames of a finished run from its VTU files")
    fr.add_argument("run_dir", help="output folder of a run (with particles.vtu.series / cylinders.vtu.series)")
    fr.add_argument("--color-by", default="pressure", choices=["pressure", "velocity", "number_density", "type"],
                    help="field that colours the fluid (default pressure)")
    fr.add_argument("--color-cylinders-by", choices=["auto", "speed", "size", "none"],
                    help="what colours the cylinders: speed |v| [m/s], size (diameter [m]), none (one orange colour) "
                         "or auto (speed without liquid or above 100 cylinders, else none); default: the run's "
                         "output.frames.color_cylinders_by")
    fr.add_argument("--cylinder-vrange", nargs=2, type=float, metavar=("LO", "HI"),
                    help="fixed colour range of the cylinders (m/s or m; default: the run's "
                         "output.frames.cylinder_vrange, else 0 to the 99th percentile of each frame's speeds, or "
                         "its smallest to largest diameter)")
    fr.add_argument("-o", "--output", help="folder for the PNGs (default RUN_DIR/frames_<color-by>)")
    fr.add_argument("--video", metavar="OUT.mp4", help="also join the frames into an mp4 (needs taichi-mps[video])")
    fr.add_argument("--fps", type=float, default=25.0, help="video frame rate (default 25)")


def main(argv: list[str] | None = None) -> int:
    try:
        from .run import interrupt

        interrupt.install()
        return _main(argv)
    except KeyboardInterrupt:
        print("taichi-mps: interrupted", file=sys.stderr)
        return 130
    except ImportError:
        mod = sys.modules.get(f"{__package__}.interrupt")
        if mod is not None and mod.pending():   # Ctrl-C during a C extension's import surfaces as ImportError
            print("taichi-mps: interrupted", file=sys.stderr)
            return 130
        raise


def _main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = _parser().parse_args(argv)
    if getattr(args, "output", None) is not None and not args.output.strip():
        # Path('') is the current folder: never written into by accident
        print(f"taichi-mps {args.command}: -o '': empty path; give a folder", file=sys.stderr)
        return 2
    if args.command == "frames":
        from .io.frames import main as frames_main
        return frames_main(args)
    if args.command == "report":
        from .io.report import main as report_main
        return report_main(args)
    if args.command == "bedload":
        from .io.bedload import main as bedload_main
        return bedload_main(args)
    if args.command == "sweep":
        from .studies import sweep
        return sweep.run(args)
    if args.command == "stability":
        from .studies import stability
        return stability.run(args)
    overrides = list(args.overrides)
    if args.arch:
        overrides.append(f"backend.arch={args.arch}")
    if args.threads is not None:
        overrides.append(f"backend.threads={args.threads}")
    if getattr(args, "no_progress", False):
        overrides.append("output.progress=false")
    try:
        case = load_case(args.case, overrides)
    except ConfigError as exc:
        print(f"taichi-mps: {args.case}: {exc}", file=sys.stderr)
        return 2
    if args.command == "validate":
        from .case.limits import case_warnings
        for msg in case_warnings(case):
            print(f"taichi-mps: warning: {msg}", file=sys.stderr)
        if args.print:
            print(dump_case(case), end="")
        print(f"{args.case}: ok ({_summary(case)})")
        return 0
    from .io.output import CheckpointError
    from .io.rundir import OutputDirError
    from .run.runner import EXIT_IO, Runner
    try:
        runner = Runner(case, out_dir=args.output, restart=args.restart, command_line=["taichi-mps"] + argv,
                        overwrite=args.overwrite)
    except (ConfigError, CheckpointError, OutputDirError) as exc:
        print(f"taichi-mps: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:   # the output folder cannot be created or written
        print(f"taichi-mps: cannot use the output folder: {exc}", file=sys.stderr)
        return EXIT_IO
    except KeyboardInterrupt:
        print("taichi-mps: interrupted before the run started; nothing was written", file=sys.stderr)
        return 130
    try:
        return runner.run()
    except KeyboardInterrupt:  # Ctrl-C outside the time loop (set-up, first output): nothing saved for it
        if runner._fresh and not getattr(runner, "_loop_started", False):
            print("taichi-mps: interrupted before the run started; nothing was written", file=sys.stderr)
        else:
            print("taichi-mps: interrupted; no checkpoint was written for this point", file=sys.stderr)
        return 130


def _summary(case) -> str:
    parts = [f"{case.dim}D", f"l0 = {case.domain.particle_spacing:g} m"]
    if case.fluid is not None:
        closure = ", mixing-length closure" if case.fluid.turbulence.model == "mixing_length" else ""
        parts.append(f"fluid ({case.mps.scheme}, {case.mps.pressure_solver.method}{closure})")
    if case.solids is not None:
        from .geometry import expand_cylinders, fixed_cylinders
        disks, owner = expand_cylinders(case.solids)
        fixed = int(fixed_cylinders(case.solids, disks, owner).sum())
        parts.append(f"{len(disks)} cylinders" + (f" ({fixed} fixed)" if fixed else ""))
    if case.domain.periodic:
        parts.append("periodic in x")
    if case.time.start < 0.0:
        parts.append(f"settling from t = {case.time.start:g} s")
    parts.append(f"t_end = {case.time.end:g} s")
    return ", ".join(parts)


if __name__ == "__main__":
    sys.exit(main())
