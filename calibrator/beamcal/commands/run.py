"""The office calibration job: scans → adjustment → table (.bcal + .yaml + db.xml) → report.

    calibrate.py run site/manifest.yaml --factory site/factory.xml --labels site/labels \\
        --out calibrated.bcal --report report/

Input is a manifest.yaml (scans with station / azimuth / tilt, measured baselines, optionally a
labels directory; see beamcal.manifest) or a list of pcaps. Without labels (no --labels and no
'labels:' in the manifest, or with --extract-planes) the planes are extracted automatically
(beamcal.segmentation; needs approximate station coordinates in the manifest). Without
--factory the factory table is read from the scans' own status bytes (the unit-parameter cycle
of the HDL-64E S2); with it, the two are compared and differences are reported.

The work is beamcal.pipeline.calibrate_job: extract → register → adjust → reselect → screen
(scans, planes and scan-plane associations that fail the misclosure tests are removed, each
with its reason, and the network is adjusted again). Points are kept and their range σ grows
as 1/cos α beyond 65° incidence (the paper's finding), up to 80° (beyond it, rejected);
--paper-incidence rejects > 65° without weighting, as the paper did. Progress per stage goes to stderr. No table is written from a failed or
non-converged adjustment (exit status 1; bad input: 2).
"""
from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys
import time

import numpy as np

from ..cli import UserError

#: measured on the courtyard (tools/site_study.py, seed 1, end to end): without labels 0.76 mm at
#: 80° against 1.80 mm keeping every point and 0.87 mm with the paper's 65°; with labels 0.72 mm
#: against 0.69 mm. 65° leaves floors unused on many sites (a level scan sees its floor beyond 65°).
DEFAULT_MAX_INCIDENCE_DEG = 80.0

HELP = "calibrate the laser from static scans of planes (the paper's self-calibration) and report"


def configure(parser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="MANIFEST_OR_PCAPS",
                        help="manifest.yaml, or one or more pcap/pcapng files")
    parser.add_argument("--factory", metavar="FILE",
                        help="starting (factory) table: db.xml, .yaml or .bcal (default: the table the "
                             "sensor sends in its status bytes, read from the scans)")
    parser.add_argument("--out", required=True, metavar="TABLE.bcal",
                        help="calibrated table; .yaml and .xml exports are written next to it")
    parser.add_argument("--report", metavar="DIR", help="report directory (default: TABLE_report/)")
    parser.add_argument("--labels", metavar="DIR",
                        help="per-point plane labels (the simulator's labels/); without it (and without "
                             "'labels:' in the manifest) the planes are extracted automatically, which "
                             "needs approximate station coordinates in the manifest")
    parser.add_argument("--extract-planes", action="store_true",
                        help="extract the planes automatically even if the manifest names a labels directory")
    parser.add_argument("--datum", choices=("minimal", "paper"), default="minimal",
                        help="minimal (default): scan 1 pose, one laser's β and V, scale from a "
                             "measured baseline; paper: as Glennie & Lichti fixed it")
    parser.add_argument("--max-incidence", type=float, default=DEFAULT_MAX_INCIDENCE_DEG, metavar="DEG",
                        help="reject points with a larger incidence angle (default 80: beyond it the beam's "
                             "footprint is > 5× longer and automatically extracted labels are least reliable; "
                             "between 65° and 80° the range σ grows as 1/cos α; 90 keeps every point)")
    parser.add_argument("--incidence-weighting", action="store_true", default=True,
                        help="down-weight points beyond 65° incidence (σ ∝ 1/cos α): the default")
    parser.add_argument("--no-incidence-weighting", dest="incidence_weighting", action="store_false",
                        help="every point with the same a-priori σ")
    parser.add_argument("--paper-incidence", action="store_true",
                        help="as Glennie & Lichti: reject > 65° incidence, no weighting (= --max-incidence 65 "
                             "--no-incidence-weighting); on many sites it leaves floors and level ground unused")
    parser.add_argument("--robust", choices=("huber", "none"), default=None,
                        help="robust reweighting (IRLS): huber or none (default none with labels, huber "
                             "with automatic plane extraction, whose labels hold a few returns of "
                             "neighbouring surfaces near plane intersections)")
    parser.add_argument("--variance-components", action="store_true",
                        help="estimate separate variance components for range and encoder")
    parser.add_argument("--range-sigma", type=float, default=0.015, metavar="M",
                        help="a-priori σ of a range [m] (default 0.015)")
    parser.add_argument("--encoder-sigma", type=float, default=0.026, metavar="DEG",
                        help="a-priori σ of an encoder angle [deg] (default 0.026)")
    parser.add_argument("--max-group-points", type=int, default=None, metavar="N",
                        help="use about N returns of each laser on each plane in each scan (every k-th; "
                             "default: all): large surfaces then weigh less against the rest")
    parser.add_argument("--max-iterations", type=int, default=None, metavar="N")
    parser.add_argument("--tolerance", type=float, default=None,
                        help="convergence tolerance (the adjustment's default if not given)")
    parser.add_argument("--strict-planes", action="store_true",
                        help="refuse planes that are unusable (seen by one scan only, or too few points "
                             "below the incidence limit) instead of dropping them with a warning")
    parser.add_argument("--min-planar-points", type=int, default=None, metavar="N",
                        help="refuse a scan with fewer labelled points (default 200)")
    parser.add_argument("--no-screening", action="store_true",
                        help="do not test the adjusted network and remove inconsistent scans, planes "
                             "or associations (report the first adjustment as it is)")


class _Progress:
    """Stage headers and lines on stderr, with elapsed time."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.start = time.monotonic()
        self.stage_start = self.start

    def stage(self, number: int, total: int, title: str) -> None:
        self.stage_start = time.monotonic()
        self.line(f"[{number}/{total}] {title}")

    def line(self, message: str) -> None:
        print(f"{time.monotonic() - self.start:7.1f}s {message}", file=self.stream, flush=True)

    def __call__(self, *args, **kwargs) -> None:
        """Progress callback of the adjustment: a message, or (iteration, fields...) / keywords."""
        if len(args) == 1 and isinstance(args[0], str) and not kwargs:
            self.line("  " + args[0])
            return
        if len(args) == 1 and isinstance(args[0], dict):
            kwargs, args = args[0], ()
        parts = [str(a) for a in args] + [f"{k} {_fmt(v)}" for k, v in kwargs.items()]
        self.line("  " + ", ".join(parts))


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _options(args, progress):
    from .. import adjustment
    values = dict(range_sigma_m=args.range_sigma, encoder_sigma_rad=math.radians(args.encoder_sigma),
                  datum=args.datum, max_incidence_deg=args.max_incidence,
                  incidence_weighting=bool(args.incidence_weighting), robust=args.robust,
                  estimate_variance_components=bool(args.variance_components), progress=progress,
                  raise_on_nonconvergence=False)  # a failed run still gets its report, never a table
    if args.max_iterations is not None:
        values["max_iterations"] = args.max_iterations
    if args.max_group_points is not None:
        if args.max_group_points < 20:
            raise UserError(f"--max-group-points {args.max_group_points}: expected at least 20")
        values["max_points_per_group"] = args.max_group_points
    if args.tolerance is not None:
        values["tolerance"] = args.tolerance
    return adjustment.AdjustmentOptions(**values)


#: a scan whose unit-parameter bytes differ from the others' in at least this many bytes is from
#: another sensor (corrupt single bytes are outvoted and counted, not refused)
FOREIGN_STREAM_BYTES = 20


def _factory(args, job_manifest, progress):
    """The starting table: --factory, else the manifest's 'factory:' file, else the unit-parameter
    cycle of the scans; with a file and a cycle, their differences beyond the stream's
    quantisation are reported."""
    from .. import calfiles, unit_params
    path, flag = args.factory, "--factory"
    named = job_manifest.raw.get("factory") if isinstance(job_manifest.raw, dict) else None
    if not path and isinstance(named, str) and job_manifest.path is not None:
        path, flag = str(job_manifest.path.parent / named), "manifest factory:"
    pcaps = [s.pcap for s in job_manifest.scans]
    stream = info = None
    try:
        stream, info = unit_params.factory_table_from_pcaps(pcaps)
    except (unit_params.UnitParameterError, OSError, ValueError) as error:
        info = getattr(error, "info", None)
        if info is not None and info.bytes_unresolved >= FOREIGN_STREAM_BYTES:
            raise UserError(f"the scans' status bytes disagree: {info.bytes_unresolved} bytes of the unit-parameter "
                            f"stream were seen with different values ({info.rejected_text()}): a capture of "
                            "another sensor among the scans? Check the scans' origin") from None
        if not path:
            raise UserError(f"no --factory given and the scans carry no usable factory table: {error}; "
                            "pass --factory db.xml (or .yaml, .bcal)") from None
    if info is not None:
        foreign = {c: n for c, n in info.disagreeing_captures.items() if n >= FOREIGN_STREAM_BYTES}
        if foreign:
            names = [job_manifest.scans[c].name if c < len(job_manifest.scans) else f"capture {c}" for c in foreign]
            raise UserError(
                "the status bytes of scan(s) " + ", ".join(f"{n} ({foreign[c]} bytes)" for n, c in zip(names, foreign))
                + " carry another unit-parameter table than the other scans: a capture of another sensor "
                  "(or of this one re-calibrated); remove it from the manifest or capture it again")
    if not path:
        progress.line(f"  factory table from the sensor's status bytes ({info}): {stream.laser_count} lasers")
        return stream, "status bytes of the scans"
    try:
        factory = calfiles.read_calibration(path)
    except (calfiles.CalibrationFileError, ValueError, OSError) as error:
        raise UserError(f"{flag} {path}: {error}") from None
    progress.line(f"  factory table {path} ({flag}): {factory.laser_count} lasers, model {factory.model}")
    if stream is not None:
        differences = unit_params.compare_tables(factory, stream)
        for line in differences[:8]:
            progress.line(f"  warning: {flag} differs from the sensor's own table: {line}")
        if len(differences) > 8:
            progress.line(f"  warning: … {len(differences) - 8} more differences")
        if not differences:
            progress.line("  the sensor's own table (status bytes) agrees within its quantisation")
    return factory, str(path)


def run(args) -> int:
    from .. import manifest as manifest_io, pipeline, report, table_io, calfiles
    from ..model import CalibrationTable
    progress = _Progress()
    out = pathlib.Path(args.out)
    report_dir = pathlib.Path(args.report) if args.report else out.with_name(out.stem + "_report")
    if out.suffix.lower() != ".bcal":
        raise UserError(f"--out {out}: the calibrated table is a .bcal file (exports are written next to it)")
    if not out.parent.exists():
        raise UserError(f"--out {out}: directory {out.parent} does not exist")
    if args.paper_incidence:
        if args.max_incidence not in (65.0, DEFAULT_MAX_INCIDENCE_DEG):
            raise UserError("--paper-incidence rejects beyond 65°: give it or --max-incidence, not both")
        args.max_incidence, args.incidence_weighting = 65.0, False
    if args.max_incidence is not None and not 0 < args.max_incidence <= 90:
        raise UserError(f"--max-incidence {args.max_incidence:g}: expected 0 < DEG ≤ 90")
    total = 6

    progress.stage(1, total, "loading scans")
    try:
        job_manifest = manifest_io.read_inputs(args.inputs)
    except manifest_io.ManifestError as error:
        raise UserError(str(error)) from None
    factory, factory_source = _factory(args, job_manifest, progress)
    progress.line(f"  {len(job_manifest.scans)} scans, {len(job_manifest.baselines)} measured baselines"
                  + (f", stations {', '.join(sorted({s.station for s in job_manifest.scans}))}"))
    extract = not args.labels and (args.extract_planes or job_manifest.labels_dir is None)
    if args.labels and args.extract_planes:
        raise UserError("give either --labels DIR or --extract-planes, not both")
    if args.robust is None:
        args.robust = "huber" if extract else "none"
        if extract:
            progress.line("  robust reweighting (Huber) on, the default with automatic plane extraction "
                          "(--robust none to turn it off)")
    if args.robust == "none":
        args.robust = None
    min_planar = args.min_planar_points if args.min_planar_points is not None else manifest_io.MIN_PLANAR_POINTS
    try:
        job = manifest_io.load_job(job_manifest, args.labels, progress=progress.line,
                                   without_labels=extract, min_planar_points=min_planar)
    except manifest_io.ManifestError as error:
        raise UserError(str(error)) from None

    incidence = (f"reject > {args.max_incidence:g}°" if args.max_incidence is not None else "all points")
    incidence += ", weighted beyond 65°" if args.incidence_weighting else ", unweighted"
    options = pipeline.PipelineOptions(
        adjustment=_options(args, progress), extract=extract, strict_planes=bool(args.strict_planes),
        min_planar_points=min_planar,
        screening=pipeline.ScreeningOptions(enabled=not args.no_screening))
    progress.stage(2, total, f"planes, registration and adjustment (datum {args.datum}, incidence: {incidence}"
                   + (", huber" if args.robust else "") + (", variance components" if args.variance_components else "") + ")")
    try:
        outcome = pipeline.calibrate_job(job, factory, options, progress=lambda m: progress.line("  " + m))
    except pipeline.PipelineInputError as error:
        raise UserError(str(error)) from None
    except pipeline.PipelineError as error:
        print(f"calibrate.py run: error: {error}; no table written", file=sys.stderr)
        return 1
    result, obs, poses0 = outcome.result, outcome.observations, outcome.initial_poses
    job.observations, job.plane_ids = obs, outcome.plane_ids
    if result.variance_components:
        progress.line("  variance components: " + ", ".join(f"{k} {v:.6g}" for k, v in result.variance_components.items()))

    progress.stage(3, total, "covariance and correlations")
    from ..report import max_abs_correlation
    if len(result.parameter_names):
        sigma = np.sqrt(np.clip(np.diag(result.covariance), 0, None))
        top = max_abs_correlation(result.parameter_names, result.correlation)
        progress.line(f"  {len(result.parameter_names)} laser and pose parameters, largest |ρ| "
                      f"{top['value']:.3f} ({' / '.join(top['parameters'])}); median σ {np.median(sigma):.3g}")
    precision = report.predicted_precision(result)
    progress.line("  predicted point error (covariance, 2–100 m, rigid alignment): " + report.precision_text(precision))
    for line in outcome.warnings:
        progress.line(f"  warning: {line}")
    for removal in outcome.removals:
        progress.line(f"  screening removed {removal.text()}")

    truth = _versus_truth(job_manifest, job, factory, result, progress) if job_manifest.truth_path else None
    truth_parameters = truth.pop("_truth_parameters", None) if truth else None
    meta = {"inputs": [str(p) for p in args.inputs], "factory": factory_source,
            "options": {"datum": args.datum, "max_incidence_deg": args.max_incidence,
                        "incidence_weighting": bool(args.incidence_weighting), "robust": args.robust,
                        "variance_components": bool(args.variance_components),
                        "range_sigma_m": args.range_sigma, "encoder_sigma_deg": args.encoder_sigma,
                        "screening": not args.no_screening},
            "max_incidence_deg": args.max_incidence,
            "baselines": [dataclasses.asdict(b) for b in obs.baselines],
            "scan_loads": [dataclasses.asdict(load) for load in job.loads],
            "registration_rms_m": [float(x) for x in outcome.registration_rms_m],
            "plane_ids": [int(x) for x in outcome.plane_ids],
            "dropped_planes": [{"plane": k, "reason": r} for k, r in outcome.dropped_planes],
            "screening_removed": [dataclasses.asdict(r) for r in outcome.removals],
            "network_health": outcome.health,
            "plane_source": "automatic extraction" if outcome.extraction else "labels",
            "plane_extraction": outcome.extraction,
            "warnings": outcome.warnings}

    if not outcome.ok:
        why = "did not converge" if not result.converged else "is not consistent"
        progress.stage(4, total, f"table NOT written: the adjustment {why}")
        meta["table_out"] = f"not written (the adjustment {why})"
        meta["error"] = outcome.error
        progress.stage(5, total, f"report {report_dir}")
        report.write_report(report_dir, obs, result, outcome.initial_table, poses0, meta=meta, truth=truth,
                            truth_parameters=truth_parameters, precision=precision)
        print(f"calibrate.py run: error: {outcome.error}; no table written (report in {report_dir})",
              file=sys.stderr)
        return 1

    progress.stage(4, total, f"writing table {out}")
    table: CalibrationTable = result.table.copy(label="beamcal run", variance_factor=float(result.variance_factor),
                                                created_unix_s=int(time.time()))
    try:
        table_id = table_io.write_table(table, out)
        exports = [out.with_suffix(".yaml"), out.with_suffix(".xml")]
        for path in exports:
            calfiles.write_calibration(table, path)
    except (table_io.TableError, calfiles.CalibrationFileError, OSError) as error:
        raise UserError(f"cannot write the table: {error}") from None
    progress.line(f"  table id 0x{table_id:08x}; exports {exports[0].name}, {exports[1].name}")
    meta["table_out"] = str(out)
    meta["table_id"] = f"0x{table_id:08x}"

    progress.stage(5, total, f"report {report_dir}")
    summary = report.write_report(report_dir, obs, result, outcome.initial_table, poses0, meta=meta, truth=truth,
                                  truth_parameters=truth_parameters, precision=precision)
    progress.line(f"  misclosure RMSE {summary['misclosure_rmse_before_m']:.4f} m → "
                  f"{summary['misclosure_rmse_after_m']:.4f} m; variance factor {summary['variance_factor']:.4f}")
    progress.stage(6, total, "done")
    progress.line(f"  {report_dir / 'index.html'}, {report_dir / 'summary.json'}")
    return 0


def _versus_truth(job_manifest, job, factory, result, progress):
    """The simulator's truth beside the manifest: point error of the factory and the calibrated
    table (one rigid alignment, beamcal.evaluation), parameters within 3σ in the adjustment's
    datum, and the misclosure noise floor. Optional: never fails the job."""
    base = job_manifest.truth_path.parent
    named = job_manifest.raw.get("truth") if isinstance(job_manifest.raw.get("truth"), dict) else {}
    truth_yaml = base / str(named.get("table", "truth.yaml"))
    truth_json = base / str(named.get("poses_planes", "truth.json"))
    if not truth_yaml.exists():
        return None
    try:
        from .. import calfiles, evaluation
        true_table = calfiles.read_calibration(truth_yaml)
        before = evaluation.point_error(factory, true_table)
        after = evaluation.point_error(result.table, true_table)
        out = {"point_error_rms_factory_m": before["rms_m"], "point_error_rms_calibrated_m": after["rms_m"],
               "point_error_max_calibrated_m": after["max_m"],
               "point_error_rms_calibrated_scale_free_m": after["rms_scale_free_m"],
               "scale_error_calibrated_ppm": after["scale_error_ppm"],
               "point_error_improvement": before["rms_m"] / after["rms_m"] if after["rms_m"] > 0 else None}
        poses, planes = _truth_poses_planes(truth_json, job)
        if poses is not None:
            check = evaluation.parameter_check(result, true_table, poses)
            out["laser_parameters_within_3sigma"] = check["laser_within"]
            out["_truth_parameters"] = check["truth_parameters"]
            out["pose_parameters_within_3sigma"] = check["pose_within"]
            if planes is None and getattr(job, "extracted", False):
                from .. import adjustment
                planes = np.asarray(adjustment.initial_planes_from_points(
                    job.observations, true_table, poses, max_points_per_group=None))
            if planes is not None:
                out["misclosure_rmse_true_table_m"] = evaluation.misclosure_floor(
                    job.observations, true_table, poses, planes, mask=np.asarray(result.used, bool))
    except Exception as error:  # noqa: BLE001 — the truth is optional, report why it is missing
        progress.line(f"  versus truth: skipped ({type(error).__name__}: {error})")
        return None
    progress.line("  versus truth: " + ", ".join(f"{k} {v:.4g}" for k, v in out.items() if isinstance(v, float)))
    return out


def _truth_poses_planes(path, job):
    """True poses (in the job's scan order) and planes (in its plane numbering) from truth.json."""
    if not path.exists():
        return None, None
    data = json.loads(path.read_text())
    poses = data.get("poses")
    if isinstance(poses, dict):
        poses = [poses.get(s.name) for s in job.observations.scans]
    elif isinstance(poses, list) and poses and isinstance(poses[0], dict):
        by_name = {p.get("name"): p for p in poses}
        poses = [by_name.get(s.name) for s in job.observations.scans]
    if not poses or any(p is None for p in poses):
        return None, None
    from ..geometry import POSE_NAMES
    poses = np.array([[p[k] for k in POSE_NAMES] if isinstance(p, dict) else p for p in poses], dtype=np.float64)
    planes = data.get("planes")
    if getattr(job, "extracted", False):
        return poses, None      # extracted planes have no truth ids; the caller fits them
    if isinstance(planes, list) and planes:
        if isinstance(planes[0], dict):
            by_id = {int(p.get("id", k)): p for k, p in enumerate(planes)}
            planes = [by_id[int(i)] for i in job.plane_ids]
            planes = np.array([list(p["normal"]) + [p.get("d_m", p.get("d"))] if "normal" in p else [p["nx"], p["ny"], p["nz"], p["d"]]
                               for p in planes], dtype=np.float64)
        else:
            planes = np.asarray(planes, dtype=np.float64)[job.plane_ids]
    else:
        planes = None
    return poses, planes
