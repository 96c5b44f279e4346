"""The ``rcmsnake`` command line: ``simulate``, ``fit``, ``scenario``, ``reach``, ``sweep`` and ``view``.

Every error of the package (bad file, bad value, unreachable target) is printed as one
line ``rcmsnake: error: ...`` and the command exits with status 2, without a traceback.

``simulate``, ``reach`` and ``sweep`` are the face of their jobs: they read the inputs, run
the job with a :class:`~rcmsnake.outputs.feedback.StderrReporter` (one line per phase on
stderr, a progress bar; none with ``--quiet``) and hand the result to the writers of
:mod:`rcmsnake.outputs`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import RcmSnakeError
from .reporting import SILENT, Reporter

if TYPE_CHECKING:  # pragma: no cover
    from .planning.lesion import Lesion
    from .scenario.schema import Scenario

__all__ = ["main"]


def _reporter(args: argparse.Namespace) -> Reporter:
    """The command's feedback on stderr (none with --quiet); main() ends an open bar's line
    before it prints an error."""
    if getattr(args, "quiet", False):
        return SILENT
    from .outputs.feedback import StderrReporter

    reporter = StderrReporter(sys.stderr)
    args.reporter = reporter
    return reporter


def _load_scenario(args: argparse.Namespace, reporter: Reporter):
    from .scenario.schema import load_scenario

    reporter.phase("reading", f"scenario {args.scenario or '(embedded default)'}")
    return load_scenario(args.scenario, force=args.force)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from .outputs.runs import simulate
    from .simulation.summary import summary

    reporter = _reporter(args)
    scenario = _load_scenario(args, reporter)
    path: dict[str, object] = {}
    if args.path is not None:
        path.update(kind="csv", file=str(Path(args.path).resolve()))
    if args.path_kind is not None:
        path["kind"] = args.path_kind
    if args.path_frame is not None:
        path["frame"] = args.path_frame
    if args.speed is not None:
        path["speed_mm_s"] = args.speed
    overrides: dict[str, dict[str, object]] = {}
    if path:
        overrides["path"] = path
    if args.plant is not None:
        overrides["plant"] = {"model": args.plant}
    if args.tip_sensor:
        overrides["sensing"] = {"tip_sensor": True}
    collision = {key: str(Path(value).resolve()) for key, value in
                 (("lesion", args.lesion), ("free_space", args.free_space)) if value}
    if collision:  # --lesion / --free-space: the run keeps the tool in that free space
        overrides["collision"] = {"enabled": True, **collision}
    if overrides:
        scenario = scenario.with_overrides(**overrides)
    result = simulate(scenario, out_dir=args.out, plots=not args.no_plots, viewer=not args.no_viewer,
                      reporter=reporter)
    if not args.quiet:
        print(summary(result))
        print(f"outputs written to {result.out_dir}/")
    return 0


_FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def _require_matplotlib() -> None:
    from .extras import require

    require("figures")


def _cmd_fit(args: argparse.Namespace) -> int:
    from .calibration.fit import calibrate_file, fit_constant_curvature

    if args.plot:  # checked before any work, so a bad option writes nothing
        if Path(args.plot).suffix.lower() not in _FIGURE_SUFFIXES:
            raise RcmSnakeError(f"--plot {args.plot}: the figure must end in {', '.join(_FIGURE_SUFFIXES)}")
        _require_matplotlib()
    fit = calibrate_file(args.data, None, allow_bent=args.force)
    cc, cc_x, cc_z = fit_constant_curvature(fit.data)
    if args.plot:
        from .calibration.figures import plot_fig4

        plot_fig4(fit, fit.data, args.plot, constant_curvature=cc)
    fit.model.save(args.out, inputs=[("calibration data", args.data)])  # last: a failure above leaves no file
    print(fit.summary())
    print(f"constant-curvature model (35 mm arc) for comparison: rms x {cc_x:.4f} mm, z {cc_z:.4f} mm")
    print(f"calibration written to {args.out}")
    if args.plot:
        print(f"figure written to {args.plot}")
    return 0


def _cmd_scenario(args: argparse.Namespace) -> int:
    from .scenario.schema import default_scenario_text, load_scenario

    if args.check:
        from .simulation.reachability import check_reachable

        scenario = load_scenario(args.check, force=args.force)
        check_reachable(scenario, scenario.build())
        print(f"{args.check}: ok")
        return 0
    sys.stdout.write(default_scenario_text())
    return 0


def _lesion_overrides(args: argparse.Namespace) -> dict[str, object]:
    """The [lesion] keys given on the command line (checked like a scenario file's)."""
    names = ("frame", "cutter_radius_mm", "voxel_mm", "spacing_mm", "label")
    keys = {k: getattr(args, k, None) for k in names}
    if args.transform is not None and args.frame is None:
        keys["frame"] = "world"  # the transform maps the file into the world frame
    return {k: v for k, v in keys.items() if v is not None}


def _lesion_parts(path: str) -> tuple[str, ...]:
    """The optional part reading this lesion file needs (mesh, NIfTI), if any."""
    from .extras import lesion_part

    part = lesion_part(path)
    return (part,) if part else ()


def _read_lesion(args: argparse.Namespace, scenario: Scenario, margin: float = 0.0) -> Lesion:
    """The lesion file of ``reach`` / ``sweep``, with the scenario's [lesion] keys and --transform."""
    from .planning.lesion import load_lesion

    opts = scenario.settings.lesion
    return load_lesion(args.lesion, frame=opts.frame, hole=scenario.hole(), voxel=opts.voxel,
                       margin=margin, to_world=opts.to_world_mm, transform=args.transform, label=opts.label)


def _read_free_space(args: argparse.Namespace, scenario: Scenario) -> Lesion:
    """The --free-space mask of ``reach``: the lesion's formats, frame and CT transform (0/1 mask)."""
    from .planning.lesion import load_lesion

    opts = scenario.settings.lesion
    return load_lesion(args.free_space, frame=opts.frame, hole=scenario.hole(), voxel=opts.voxel,
                       to_world=opts.to_world_mm, transform=args.transform)


def _add_lesion_arguments(parser: argparse.ArgumentParser) -> None:
    """The lesion, the scenario and the [lesion] options that ``reach`` and ``sweep`` share."""
    parser.add_argument("lesion",
                        help="lesion mesh (STL, OBJ, PLY; mm) or voxel mask (.npz: mask, affine in mm; "
                             ".nii, .nii.gz)")
    parser.add_argument("scenario", nargs="?", help="scenario TOML file (default: embedded)")
    parser.add_argument("--frame", choices=["hole", "world"],
                        help="coordinates of the lesion file: hole 0's frame or the world "
                             "(default: lesion.frame)")
    parser.add_argument("--cutter-radius-mm", type=float, metavar="R",
                        help="radius of the cutter sphere at the tip [mm] (default: lesion.cutter_radius_mm)")
    parser.add_argument("--transform", metavar="FILE",
                        help="CT-to-robot registration, an ITK transform file (.tfm/.txt, LPS, robot "
                             "fixed, CT moving); implies --frame world (see also lesion.to_world)")
    parser.add_argument("--label", type=int, metavar="N",
                        help="read label N of a label map (default: lesion.label; 0: a 0/1 mask)")
    _add_force_argument(parser)


def _add_collision_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    """``--collision`` (``what`` it does) and ``--free-space``, as ``reach`` and ``sweep`` share them."""
    parser.add_argument("--collision", action="store_true", help=f"{what} (collision.enabled)")
    parser.add_argument("--free-space", metavar="MASK",
                        help="CT free-space mask (other voids; same formats and frame as the lesion, on the "
                             "lesion's grid); implies --collision")


def _add_force_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--force", action="store_true",
                        help="skip the plausibility checks that can be skipped ([checks] allow)")


def _cmd_reach(args: argparse.Namespace) -> int:
    import time

    from .outputs import REACH_FILES, OutputDirectory, require_outputs, write_reach
    from .planning.reach import reach, reach_summary
    from .provenance import scenario_inputs

    reporter = _reporter(args)
    scenario = _load_scenario(args, reporter)
    lesion_keys = _lesion_overrides(args)
    if lesion_keys:
        scenario = scenario.with_overrides(lesion=lesion_keys)
    if args.collision or args.free_space:  # --free-space implies --collision
        scenario = scenario.with_overrides(collision={"enabled": True})
    require_outputs(plots=not args.no_plots, viewer=False, parts=_lesion_parts(args.lesion),
                    reporter=reporter)
    out = Path(args.out)
    named = (("transform", "transform"), ("free space", "free_space"))  # the other files read
    extra = [(role, getattr(args, key)) for role, key in named if getattr(args, key, None)]
    # checks --out before any work: a bad one (or one holding an input) writes nothing
    OutputDirectory(out, known=REACH_FILES,
                    inputs=[args.lesion, *(p for _, p in (*extra, *scenario_inputs(scenario)))])
    start = time.perf_counter()
    reporter.phase("reading", f"lesion {args.lesion}")
    lesion = _read_lesion(args, scenario)
    free_space = _read_free_space(args, scenario) if args.free_space else None
    report = reach(scenario, lesion, reporter=reporter, free_space=free_space)
    elapsed = time.perf_counter() - start
    write_reach(report, out, plots=not args.no_plots, reporter=reporter,
                inputs=[*scenario_inputs(scenario), *extra])
    if not args.quiet:
        print(reach_summary(report))
        print(f"reach computed in {elapsed:.2f} s; outputs written to {out}/")
    return 0


def _hole_argument(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        raise RcmSnakeError(f"--hole must be a hole number (0, 1, ...) or auto, got {text!r}") from None
    if value < 0:
        raise RcmSnakeError(f"--hole must be a hole number (0, 1, ...) or auto, got {text!r}")
    return value


def _cmd_sweep(args: argparse.Namespace) -> int:
    from .outputs import KNOWN_FILES, OutputDirectory, require_outputs, sweep
    from .provenance import scenario_inputs
    from .simulation.sweep import sweep_summary
    from .simulation.sweep_collision import collision_summary

    hole = _hole_argument(args.hole)
    reporter = _reporter(args)
    scenario = _load_scenario(args, reporter)
    keys = _lesion_overrides(args)
    overrides: dict[str, dict[str, object]] = {}
    if keys:
        overrides["lesion"] = keys
    if args.speed is not None:
        overrides["path"] = {"speed_mm_s": args.speed}
    if args.collision or args.free_space:  # --free-space implies --collision
        overrides["collision"] = {"enabled": True}
    if overrides:
        scenario = scenario.with_overrides(**overrides)
    require_outputs(plots=not args.no_plots, viewer=not args.no_viewer,
                    parts=("sweep", *_lesion_parts(args.lesion)), reporter=reporter)
    # checks before any work: a bad --out (or one holding an input) writes nothing
    others = [p for p in (getattr(args, "transform", None), args.free_space) if p]
    OutputDirectory(args.out, known=KNOWN_FILES, announce=False,
                    inputs=[args.lesion, *others, *(p for _, p in scenario_inputs(scenario))])
    if hole != "auto":
        scenario.hole_table(hole)
    reporter.phase("reading", f"lesion {args.lesion}")
    lesion = _read_lesion(args, scenario, scenario.settings.lesion.sweep_margin)
    free_space = _read_free_space(args, scenario) if args.free_space else None
    if free_space is not None:
        from .planning.freespace import check_same_grid

        check_same_grid(lesion, free_space)  # another grid: one line, before any work
    result = sweep(scenario, lesion, hole=hole, out_dir=args.out, plots=not args.no_plots,
                   viewer=not args.no_viewer, reporter=reporter, free_space=free_space)
    if not args.quiet:
        print(sweep_summary(result))
        bone = collision_summary(result.coverage)
        if bone:
            print(bone)
        print(f"outputs written to {result.out_dir}/")
    return 0


def _cmd_study(args: argparse.Namespace) -> int:
    from .study import run_study

    result = run_study(args.study, out=args.out, scheduler=args.scheduler, workers=args.workers,
                       resume=args.resume, dry_run=args.dry_run, plots=not args.no_plots,
                       progress=not args.quiet)
    if not args.quiet and not args.dry_run:
        print(f"study {result.study_hash}: {result.total} jobs, ran {result.ran} now; {result.ok} ok, "
              f"{result.failed} failed, {result.lost} lost; {result.elapsed_s:.1f} s")
        print(f"outputs written to {result.out_dir}/ (results.parquet, results.csv, report.md)")
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from .viz.viewer import write_viewer

    out = write_viewer(Path(args.results), Path(args.out) if args.out else None)
    print(f"viewer written to {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rcmsnake",
        description="Control of a UR5 + snake-like manipulator through a remote center of motion.",
    )
    parser.add_argument("--version", action=_Version,
                        help="print the version (and the git commit when run from a checkout)")
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="run a scenario (default: the paper's set-up)")
    sim.add_argument("scenario", nargs="?", help="scenario TOML file (default: embedded)")
    which = sim.add_mutually_exclusive_group()
    which.add_argument("--path", help="path CSV with columns x_mm,y_mm,z_mm")
    which.add_argument("--path-kind", choices=["lesion", "smooth", "raster"],
                       help="built-in path instead of the scenario's")
    sim.add_argument("--path-frame", choices=["hole", "world"],
                     help="frame of the path points (default: path.frame; auto: the frame the CSV records, "
                          "else hole)")
    sim.add_argument("--speed", type=float, metavar="MM_S", help="tip reference speed [mm/s]")
    sim.add_argument("--plant", choices=["controller", "data"],
                     help="plant SDM: the controller's model or the raw-data interpolant")
    sim.add_argument("--tip-sensor", action="store_true", help="close the loop on a measured tip")
    sim.add_argument("--lesion", metavar="FILE",
                     help="lesion (mesh or mask, [lesion] keys) whose voxels are free space: the shaft and "
                          "SDM body are kept in bore, channel and lesion (collision.lesion; implies "
                          "collision.enabled; writes body.csv)")
    sim.add_argument("--free-space", metavar="MASK",
                     help="CT free-space mask (other voids; on the lesion's grid, or alone) "
                          "(collision.free_space; implies collision.enabled)")
    sim.add_argument("--out", default="results", help="output directory (default: results)")
    sim.add_argument("--no-plots", action="store_true", help="skip the figures")
    sim.add_argument("--no-viewer", action="store_true", help="skip the interactive viewer.html")
    sim.add_argument("--quiet", action="store_true",
                     help="print nothing on success (and no progress on stderr)")
    _add_force_argument(sim)
    sim.set_defaults(func=_cmd_simulate)

    fit = sub.add_parser("fit", help="fit the SDM model (paper eq. 3) to calibration data")
    fit.add_argument("data", help="CSV with columns cable_mm,tip_x_mm,tip_z_mm")
    fit.add_argument("--out", required=True, help="calibration JSON to write")
    fit.add_argument("--plot", help="write the paper's Fig. 4 to this PNG")
    fit.add_argument("--force", action="store_true",
                     help="accept a straight tip off the shaft axis (a pre-bent SDM)")
    fit.set_defaults(func=_cmd_fit)

    scen = sub.add_parser("scenario", help="print the default scenario or check a file")
    group = scen.add_mutually_exclusive_group(required=True)
    group.add_argument("--dump", action="store_true", help="print the embedded default scenario")
    group.add_argument("--check", metavar="FILE", help="validate a scenario file and its set-up")
    _add_force_argument(scen)
    scen.set_defaults(func=_cmd_scenario)

    rch = sub.add_parser("reach", help="how much of a lesion the SDM reaches through each screw hole")
    _add_lesion_arguments(rch)
    rch.add_argument("--voxel-mm", type=float, metavar="H",
                     help="voxel edge of a mesh lesion's grid [mm] (default: lesion.voxel_mm)")
    _add_collision_arguments(rch, "also report collision-aware reach: shaft and SDM body in free space")
    rch.add_argument("--out", default="results-reach", help="output directory (default: results-reach)")
    rch.add_argument("--no-plots", action="store_true", help="skip the figures")
    rch.add_argument("--quiet", action="store_true",
                     help="print nothing on success (and no progress on stderr)")
    rch.set_defaults(func=_cmd_reach)

    swp = sub.add_parser("sweep", help="plan and execute a sweep that removes a lesion, with coverage")
    _add_lesion_arguments(swp)
    swp.add_argument("--hole", default="auto", metavar="N|auto",
                     help="screw hole to go through: 0 = [hole], 1.. = implant.holes, auto = the "
                          "best-ranked by reach (default)")
    swp.add_argument("--spacing-mm", type=float, metavar="S",
                     help="lane spacing [mm] (0: derived from the cutter radius)")
    swp.add_argument("--speed", type=float, metavar="MM_S", help="sweep speed [mm/s] (path.speed_mm_s)")
    _add_collision_arguments(swp, "keep the shaft and the SDM body in free space, the cutter off bone")
    swp.add_argument("--out", default="results-sweep", help="output directory (default: results-sweep)")
    swp.add_argument("--no-plots", action="store_true", help="skip the figures")
    swp.add_argument("--no-viewer", action="store_true", help="skip the interactive viewer.html")
    swp.add_argument("--quiet", action="store_true",
                     help="print nothing on success (and no progress on stderr)")
    swp.set_defaults(func=_cmd_sweep)

    std = sub.add_parser("study", help="run reach / sweep jobs over lesions x designs on Dask")
    std.add_argument("study", help="study TOML file (README: Studies)")
    where = std.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler (tcp://host:8786)")
    where.add_argument("--workers", type=int, metavar="N",
                       help="worker processes of the local cluster (default: one per core)")
    std.add_argument("--out", metavar="DIR", help="output folder (default: results-study)")
    std.add_argument("--resume", action="store_true", help="run only the jobs the folder has no row for")
    std.add_argument("--dry-run", action="store_true",
                     help="print the job count and estimated time; run nothing")
    std.add_argument("--no-plots", action="store_true", help="skip the summary figures")
    std.add_argument("--quiet", action="store_true", help="no progress bar, print nothing on success")
    std.set_defaults(func=_cmd_study)

    view = sub.add_parser("view", help="build the interactive 3-D viewer (viewer.html) of a run")
    view.add_argument("results", metavar="RESULTS_DIR", help="output directory of a run")
    view.add_argument("--out", metavar="FILE", help="HTML file to write (default: RESULTS_DIR/viewer.html)")
    view.set_defaults(func=_cmd_view)
    return parser


class _Version(argparse.Action):
    """``--version``: the version line, computed only when asked for (it may run git)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS,
                 default: str = argparse.SUPPRESS, help: str | None = None) -> None:
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        from .provenance import version_line

        print(version_line())
        parser.exit()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``rcmsnake`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (RcmSnakeError, OSError) as err:
        _end_feedback(args)
        print(f"rcmsnake: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _end_feedback(args)
        print("rcmsnake: interrupted", file=sys.stderr)
        return 130
    except SystemExit as stop:
        from .outputs.directory import Terminated

        if isinstance(stop, Terminated):  # SIGTERM during a run: its outputs were cleaned up
            print("rcmsnake: terminated", file=sys.stderr)
            return 143
        raise


def _end_feedback(args: argparse.Namespace) -> None:
    reporter = getattr(args, "reporter", None)
    if reporter is not None:
        reporter.end_line()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
