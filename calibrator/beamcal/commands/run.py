"""The office calibration job: scans → adjustment → table (.bcal + .yaml + db.xml) → report.

    calibrate.py run site/manifest.yaml --factory site/factory.xml --labels site/labels \\
        --out calibrated.bcal --report report/

Input is a manifest.yaml (scans with station / azimuth / tilt, measured baselines, labels
directory; see beamcal.manifest) or a list of pcaps. Without labels (no --labels and no
'labels:' in the manifest, or with --extract-planes) the planes are extracted automatically
(beamcal.segmentation; needs approximate station coordinates in the manifest); after a first
adjustment the returns of the extracted planes are selected again, within 4 robust σ of the
adjusted planes with the adjusted table, and the adjustment is repeated once. Progress per stage goes to stderr. No table
is written from a failed or non-converged adjustment (exit status 1; bad input: 2).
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

HELP = "calibrate the laser from static scans of planes (the paper's self-calibration) and report"


def configure(parser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="MANIFEST_OR_PCAPS",
                        help="manifest.yaml, or one or more pcap/pcapng files")
    parser.add_argument("--factory", required=True, metavar="FILE",
                        help="starting (factory) table: db.xml, .yaml or .bcal")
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
    parser.add_argument("--max-incidence", type=float, default=65.0, metavar="DEG",
                        help="reject points with a larger incidence angle (default 65)")
    parser.add_argument("--incidence-weighting", action="store_true",
                        help="down-weight by incidence angle instead of rejecting only")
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
    parser.add_argument("--max-iterations", type=int, default=None, metavar="N")
    parser.add_argument("--tolerance", type=float, default=None,
                        help="convergence tolerance (the adjustment's default if not given)")
    parser.add_argument("--strict-planes", action="store_true",
                        help="refuse planes that are unusable (seen by one scan only, or too few points "
                             "below the incidence limit) instead of dropping them with a warning")
    parser.add_argument("--min-planar-points", type=int, default=None, metavar="N",
                        help="refuse a scan with fewer labelled points (default 200)")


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
    if args.tolerance is not None:
        values["tolerance"] = args.tolerance
    known = {f.name for f in dataclasses.fields(adjustment.AdjustmentOptions)}
    missing = [k for k in values if k not in known and k != "progress"]
    if missing:
        raise UserError(f"this adjustment does not support: {', '.join(missing)}")
    return adjustment.AdjustmentOptions(**{k: v for k, v in values.items() if k in known})


def run(args) -> int:
    from .. import calfiles, manifest as manifest_io, report, table_io
    from ..model import CalibrationTable
    progress = _Progress()
    out = pathlib.Path(args.out)
    report_dir = pathlib.Path(args.report) if args.report else out.with_name(out.stem + "_report")
    if out.suffix.lower() != ".bcal":
        raise UserError(f"--out {out}: the calibrated table is a .bcal file (exports are written next to it)")
    if not out.parent.exists():
        raise UserError(f"--out {out}: directory {out.parent} does not exist")
    total = 6

    progress.stage(1, total, "loading scans")
    try:
        job_manifest = manifest_io.read_inputs(args.inputs)
        factory = calfiles.read_calibration(args.factory)
    except manifest_io.ManifestError as error:
        raise UserError(str(error)) from None
    except (calfiles.CalibrationFileError, ValueError, OSError) as error:
        raise UserError(f"--factory {args.factory}: {error}") from None
    progress.line(f"  factory table {args.factory}: {factory.laser_count} lasers, model {factory.model}")
    progress.line(f"  {len(job_manifest.scans)} scans, {len(job_manifest.baselines)} measured baselines"
                  + (f", stations {', '.join(sorted({s.station for s in job_manifest.scans}))}"))
    kwargs = {}
    if args.min_planar_points is not None:
        kwargs["min_planar_points"] = args.min_planar_points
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
    try:
        job = manifest_io.load_job(job_manifest, args.labels, progress=progress.line,
                                   without_labels=extract, **({} if extract else kwargs))
    except manifest_io.ManifestError as error:
        raise UserError(str(error)) from None
    obs = job.observations
    if int(obs.laser.max()) >= factory.laser_count:
        raise UserError(f"laser {int(obs.laser.max())} in the scans but the factory table has "
                        f"{factory.laser_count} lasers")
    extraction = candidates = None
    if extract:
        extraction, candidates = _extract_planes(job, job_manifest, factory, progress,
                                                 kwargs.get("min_planar_points", manifest_io.MIN_PLANAR_POINTS))
        obs = job.observations
    progress.line(f"  {len(obs)} labelled points on {len(job.plane_ids)} planes in {len(obs.scans)} scans")

    progress.stage(2, total, "initial poses and planes")
    initial_table = factory.as_eq1() if factory.model != "eq1" else factory.copy()
    prior = manifest_io.prior_poses(job_manifest)
    poses0, rms = manifest_io.register_scans(obs, factory, prior, progress=progress.line)
    progress.line(f"  plane registration: point-to-plane RMS per scan {np.nanmin(rms):.4f} … "
                  f"{np.nanmax(rms):.4f} m (factory table)")
    from .. import adjustment
    planes0 = _initial_planes(adjustment, obs, initial_table, poses0)
    progress.line(f"  {len(planes0)} initial planes fitted")
    dropped = []
    min_points = getattr(adjustment.AdjustmentOptions, "min_points_per_plane", 20)
    if not args.strict_planes:
        obs, job.plane_ids, planes0, dropped = _drop_weak_planes(
            adjustment, obs, job.plane_ids, planes0, initial_table, poses0, args.max_incidence, min_points)
        job.observations = obs
        for plane_id, reason in dropped:
            progress.line(f"  warning: plane {plane_id} dropped: {reason}")
        if dropped:
            progress.line(f"  {len(planes0)} planes kept, {len(obs)} labelled points")

    progress.stage(3, total, f"adjustment (datum {args.datum}, incidence ≤ {args.max_incidence:g}°"
                   + (", huber" if args.robust else "") + (", variance components" if args.variance_components else "") + ")")
    options = _options(args, progress)
    result = _adjust(adjustment, obs, initial_table, poses0, planes0, options, job.plane_ids, progress)
    if result is None:
        return 1
    for clean_pass in range(CLEAN_PASSES if extraction is not None else 0):
        if not result.converged:
            break
        # the extracted labels were selected on distances with the factory table: they hold
        # returns of neighbouring surfaces that its errors hid, and their residuals are truncated
        # unevenly (a biased selection). Select again among all candidates of the extracted
        # planes, symmetrically about the adjusted planes with the adjusted table, and adjust again.
        kept_ids = np.asarray(job.plane_ids)
        pool = candidates.subset(np.isin(candidates.plane, kept_ids))
        pool.plane = np.searchsorted(kept_ids, pool.plane)
        mis = adjustment.misclosures(pool, result.table, result.poses, result.planes)
        limit = _clean_limit(result)
        keep = np.isfinite(mis) & (np.abs(mis) <= limit)
        extraction.setdefault("reselected_points", []).append(int(np.count_nonzero(keep)))
        extraction.setdefault("clean_limit_m", []).append(limit)
        progress.line(f"  extracted planes, pass {clean_pass + 1}/{CLEAN_PASSES}: {int(np.count_nonzero(keep))} of "
                      f"{len(pool)} candidate returns within {limit * 1000:.1f} mm of their adjusted plane "
                      f"(were {len(obs)}); adjusting again")
        obs = pool.subset(keep)
        obs.plane = kept_ids[obs.plane]    # back to the extraction's numbering …
        _, obs.plane = np.unique(obs.plane, return_inverse=True)   # … renumbered 0..P-1
        job.plane_ids = np.unique(kept_ids[pool.plane[keep]])
        planes0 = _initial_planes(adjustment, obs, initial_table, poses0)
        if not args.strict_planes:
            obs, job.plane_ids, planes0, more = _drop_weak_planes(
                adjustment, obs, job.plane_ids, planes0, initial_table, poses0, args.max_incidence, min_points)
            dropped += more
            for plane_id, reason in more:
                progress.line(f"  warning: plane {plane_id} dropped: {reason}")
        job.observations = obs
        result = _adjust(adjustment, obs, initial_table, poses0, planes0, options, job.plane_ids, progress)
        if result is None:
            return 1
    if result.variance_components:
        progress.line("  variance components: " + ", ".join(f"{k} {v:.6g}" for k, v in result.variance_components.items()))

    progress.stage(4, total, "covariance and correlations")
    from ..report import max_abs_correlation
    if len(result.parameter_names):
        sigma = np.sqrt(np.clip(np.diag(result.covariance), 0, None))
        top = max_abs_correlation(result.parameter_names, result.correlation)
        progress.line(f"  {len(result.parameter_names)} laser and pose parameters, largest |ρ| "
                      f"{top['value']:.3f} ({' / '.join(top['parameters'])}); median σ {np.median(sigma):.3g}")
    precision = report.predicted_precision(result)
    progress.line("  predicted point error (covariance, 2–100 m, rigid alignment): " + report.precision_text(precision))
    warnings = _weak_geometry(obs, result, poses0)
    for line in warnings:
        progress.line(f"  warning: {line}")

    truth = _versus_truth(job_manifest, job, factory, result, progress) if job_manifest.truth_path else None
    truth_parameters = truth.pop("_truth_parameters", None) if truth else None
    meta = {"inputs": [str(p) for p in args.inputs], "factory": str(args.factory),
            "options": {"datum": args.datum, "max_incidence_deg": args.max_incidence,
                        "incidence_weighting": bool(args.incidence_weighting), "robust": args.robust,
                        "variance_components": bool(args.variance_components),
                        "range_sigma_m": args.range_sigma, "encoder_sigma_deg": args.encoder_sigma},
            "max_incidence_deg": args.max_incidence,
            "baselines": [dataclasses.asdict(b) for b in obs.baselines],
            "scan_loads": [dataclasses.asdict(load) for load in job.loads],
            "registration_rms_m": [float(x) for x in rms],
            "plane_ids": [int(x) for x in job.plane_ids],
            "dropped_planes": [{"plane": k, "reason": r} for k, r in dropped],
            "plane_source": "automatic extraction" if extraction else "labels",
            "plane_extraction": extraction,
            "warnings": warnings}

    if not result.converged:
        progress.stage(5, total, "table NOT written: the adjustment did not converge")
        meta["table_out"] = "not written (adjustment did not converge)"
        progress.stage(6, total, f"report {report_dir}")
        report.write_report(report_dir, obs, result, initial_table, poses0, meta=meta, truth=truth,
                            truth_parameters=truth_parameters, precision=precision)
        print(f"calibrate.py run: error: the adjustment did not converge after {result.iterations} "
              f"iterations; no table written (report in {report_dir})", file=sys.stderr)
        return 1

    progress.stage(5, total, f"writing table {out}")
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

    progress.stage(6, total, f"report {report_dir}")
    summary = report.write_report(report_dir, obs, result, initial_table, poses0, meta=meta, truth=truth,
                            truth_parameters=truth_parameters, precision=precision)
    progress.line(f"  misclosure RMSE {summary['misclosure_rmse_before_m']:.4f} m → "
                  f"{summary['misclosure_rmse_after_m']:.4f} m; variance factor {summary['variance_factor']:.4f}")
    progress.line(f"  {report_dir / 'index.html'}, {report_dir / 'summary.json'}")
    return 0


def _adjust(adjustment, obs, initial_table, poses0, planes0, options, plane_ids, progress):
    """One adjustment with its log line; None (after saying why) if it failed."""
    try:
        result = adjustment.adjust(obs, initial_table, poses0, planes0, options)
    except adjustment.AdjustmentError as error:
        message = _label_planes(str(error), plane_ids)
        progress.line(f"  adjustment failed: {message}")
        print(f"calibrate.py run: error: adjustment failed: {message}; no table written", file=sys.stderr)
        return None
    progress.line(f"  {result.iterations} iterations, converged {result.converged}, "
                  f"variance factor {result.variance_factor:.4f}, redundancy {result.redundancy}")
    return result


def _extract_planes(job, job_manifest, factory, progress, min_planar_points):
    """Label the job's returns with beamcal.segmentation (no labels given); keeps the labelled
    returns only, like load_job with labels. Returns the extraction counts (for the report)."""
    from .. import manifest as manifest_io, segmentation
    progress.line("  automatic plane extraction (no labels given)")
    start = time.monotonic()
    obs = job.observations
    try:
        found = segmentation.extract_planes(obs, factory, manifest_io.prior_poses(job_manifest),
                                            manifest=job_manifest, progress=progress.line)
    except segmentation.ExtractionError as error:
        raise UserError(f"automatic plane extraction: {error}") from None
    seconds = time.monotonic() - start
    progress.line(f"  extraction: {found.summary()} in {seconds:.1f} s")
    labels = found.labels
    for j, load in enumerate(job.loads):
        mine = labels[obs.scan == j]
        load.labelled = int(np.count_nonzero(mine >= 0))
        load.planes = int(len(np.unique(mine[mine >= 0])))
        if load.labelled < min_planar_points:
            raise UserError(f"scan {load.name}: automatic plane extraction found only {load.labelled} points "
                            f"on planes shared with other scans (at least {min_planar_points} needed); "
                            "check its station and azimuth in the manifest, or pass --labels DIR")
    obs.plane = labels
    job.observations = obs.subset(labels >= 0)
    job.plane_ids = np.arange(len(found.planes))
    job.extracted = True
    counts = dict(found.counts)
    counts["seconds"] = round(seconds, 2)
    candidates = obs.subset(found.candidates >= 0)
    candidates.plane = found.candidates[found.candidates >= 0]
    return counts, candidates


#: after a first adjustment on extracted planes, returns beyond this many robust σ of their
#: adjusted plane are dropped (never closer than CLEAN_MIN_M)
CLEAN_SIGMAS = 4.0
CLEAN_PASSES = 1
CLEAN_MIN_M = 0.02


def _clean_limit(result) -> float:
    """CLEAN_SIGMAS robust σ of the adjusted table's misclosures [m] (at least CLEAN_MIN_M)."""
    mis = np.asarray(result.misclosure_after_m, dtype=np.float64)
    used = np.asarray(result.used, bool) & np.isfinite(mis)
    if not np.any(used):
        return math.inf
    return max(CLEAN_SIGMAS * 1.4826 * float(np.median(np.abs(mis[used]))), CLEAN_MIN_M)


def _drop_weak_planes(adjustment, obs, plane_ids, planes, table, poses, max_incidence_deg, min_points):
    """Relabel (−1) the points of planes the adjustment cannot use — fewer than min_points below
    the incidence limit, or seen by one scan only — and renumber. Returns (obs, plane_ids, planes,
    [(plane id, reason)])."""
    dropped = []
    labelled = obs.plane >= 0
    incidence = adjustment.incidence_angles(obs, table, poses, planes, labelled)
    usable = labelled & (np.isfinite(incidence) & (incidence <= math.radians(max_incidence_deg))
                         if max_incidence_deg is not None else True)
    n_planes = len(planes)
    while True:
        n_used = np.bincount(obs.plane[usable], minlength=n_planes)
        pairs = np.unique(obs.plane[usable] * len(obs.scans) + obs.scan[usable])
        scans_per_plane = np.bincount(pairs // len(obs.scans), minlength=n_planes)
        present = np.bincount(obs.plane[labelled], minlength=n_planes) > 0
        weak = present & ((n_used < min_points) | (scans_per_plane < 2))
        if not np.any(weak):
            break
        for k in np.flatnonzero(weak):
            if n_used[k] < min_points:
                reason = (f"only {n_used[k]} of its {int(np.count_nonzero(obs.plane == k))} points have an "
                          f"incidence angle ≤ {max_incidence_deg:g}° (at least {min_points} needed)")
            else:
                j = int(pairs[pairs // len(obs.scans) == k][0] % len(obs.scans))
                reason = f"seen by scan {obs.scans[j].name} only (a plane must tie at least two scans)"
            dropped.append((int(plane_ids[k]), reason))
        kill = weak[np.maximum(obs.plane, 0)] & labelled
        labelled &= ~kill
        usable &= ~kill
    if not dropped:
        return obs, plane_ids, planes, dropped
    keep = np.bincount(obs.plane[labelled], minlength=n_planes) > 0
    new_index = np.cumsum(keep) - 1
    obs = obs.subset(labelled)
    obs.plane = new_index[obs.plane]
    return obs, np.asarray(plane_ids)[keep], planes[keep], dropped


#: σ above which an estimate is reported as weakly determined (a near-singular network)
WEAK_SIGMA = {"dist_scale": 1e-3, "dist_offset_m": 0.02, "vert_correction_rad": math.radians(0.05),
              "rot_correction_rad": math.radians(0.05), "horiz_offset_m": 0.02, "vert_offset_m": 0.02,
              "x_m": 0.05, "y_m": 0.05, "z_m": 0.05, "omega_rad": math.radians(0.1),
              "phi_rad": math.radians(0.1), "kappa_rad": math.radians(0.1)}
MAX_POSE_SHIFT_M = 0.5
MAX_POSE_TURN_DEG = 2.0


def _weak_geometry(obs, result, poses0) -> list:
    """Warnings for a converged but weakly determined solution: large σ, or a scan that moved far
    from its plane registration (a direction its usable planes do not fix)."""
    from ..report import parse_parameter_names
    out = []
    sigma = np.sqrt(np.clip(np.diag(np.asarray(result.covariance, dtype=np.float64)), 0, None))
    worst = {}
    for row, (kind, entity, param) in enumerate(parse_parameter_names(result.parameter_names)):
        limit = WEAK_SIGMA.get(param)
        if kind and limit and sigma[row] > limit and sigma[row] / limit > worst.get((kind, param), (0, 0))[0]:
            worst[(kind, param)] = (sigma[row] / limit, entity, sigma[row])
    for (kind, param), (_, entity, value) in sorted(worst.items()):
        name = obs.scans[entity].name if kind == "scan" and entity < len(obs.scans) else f"{kind} {entity}"
        shown = f"{math.degrees(value):.3g}°" if param.endswith("_rad") else f"{value:.3g}"
        count = sum(1 for r, (k, e, p) in enumerate(parse_parameter_names(result.parameter_names))
                    if k == kind and p == param and sigma[r] > WEAK_SIGMA[param])
        out.append(f"{param} weakly determined: σ up to {shown} ({name}; {count} {kind}(s) above "
                   f"{WEAK_SIGMA[param]:.3g}{' rad' if param.endswith('_rad') else ''})")
    shift = np.linalg.norm(result.poses[:, 3:] - poses0[:, 3:], axis=1)
    turn = np.degrees(np.abs((result.poses[:, :3] - poses0[:, :3] + np.pi) % (2 * np.pi) - np.pi)).max(axis=1)
    for j in np.flatnonzero((shift > MAX_POSE_SHIFT_M) | (turn > MAX_POSE_TURN_DEG)):
        out.append(f"scan {obs.scans[j].name} moved {shift[j]:.2f} m / {turn[j]:.2f}° from its plane registration: "
                   "its usable planes may not fix its pose (check the incidence limit and its labels)")
    return out


def _label_planes(message: str, plane_ids) -> str:
    """'plane 5' of the adjustment (renumbered index) → 'plane 5 (label 7)' when they differ."""
    import re
    ids = np.asarray(plane_ids)

    def sub(m):
        k = int(m.group(1))
        return f"plane {k} (label {ids[k]})" if k < len(ids) and ids[k] != k else m.group(0)
    return re.sub(r"\bplane (\d+)", sub, message)


def _initial_planes(adjustment, obs, table, poses) -> np.ndarray:
    return np.asarray(adjustment.initial_planes_from_points(obs, table, poses), dtype=np.float64)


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
                planes = np.asarray(adjustment.initial_planes_from_points(job.observations, true_table, poses))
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
