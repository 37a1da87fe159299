"""A hand-made AdjustmentResult (synthetic arrays) for the report tests."""
import numpy as np

from beamcal.model import CalibrationTable, PARAMETER_NAMES
from beamcal.geometry import POSE_NAMES
from beamcal.observations import AdjustmentResult, Observations, ScanInfo


def synthetic(n_points=20000, n_scans=4, n_planes=6, laser_count=64, seed=3):
    rng = np.random.default_rng(seed)
    scans = [ScanInfo(name=f"scan{j}", pcap=f"scan{j}.pcap", station="A" if j < 2 else "B",
                      azimuth_deg=90.0 * j, tilt_deg=0.0) for j in range(n_scans)]
    obs = Observations(scan=rng.integers(0, n_scans, n_points), laser=rng.integers(0, laser_count, n_points),
                       range_m=rng.uniform(2, 60, n_points), encoder_rad=rng.uniform(0, 2 * np.pi, n_points),
                       plane=rng.integers(0, n_planes, n_points), intensity=rng.integers(0, 255, n_points).astype(np.uint8),
                       scans=scans)
    factory = CalibrationTable.identity(laser_count, model="factory_two_point")
    factory.vert_correction_rad[:] = np.deg2rad(np.linspace(2, -24.9, laser_count))
    factory.dist_offset_m[:] = 1.2
    adjusted = factory.as_eq1()
    adjusted.dist_offset_m += rng.normal(0, 0.05, laser_count)
    adjusted.vert_correction_rad += np.deg2rad(rng.normal(0, 0.1, laser_count))
    poses0 = rng.normal(0, 1, (n_scans, 6))
    poses1 = poses0 + rng.normal(0, 0.001, (n_scans, 6))
    names = [f"scan{j}.{p}" for j in range(1, n_scans) for p in POSE_NAMES]
    names += [f"laser{i}.{p}" for i in range(laser_count) for p in PARAMETER_NAMES]
    q = len(names)
    a = rng.normal(size=(q, q + 5))
    cov = a @ a.T * 1e-6
    d = np.sqrt(np.diag(cov))
    corr = cov / np.outer(d, d)
    incidence = rng.uniform(0, np.deg2rad(85), n_points)
    used = incidence < np.deg2rad(65)
    rr = np.where(used, rng.normal(0, 0.015, n_points), np.nan)
    re = np.where(used, rng.normal(0, np.deg2rad(0.026), n_points), np.nan)
    mb = np.where(used, rng.normal(0, 0.04, n_points), np.nan)
    ma = np.where(used, rng.normal(0, 0.012, n_points), np.nan)
    result = AdjustmentResult(
        table=adjusted, poses=poses1, planes=rng.normal(size=(n_planes, 4)), variance_factor=1.02,
        redundancy=int(used.sum()) - 500, counts={"m": int(used.sum()), "n": 2 * int(used.sum()), "u": 500 + n_planes,
                                                  "c": n_planes, "r": int(used.sum()) - 500},
        iterations=4, converged=True, parameter_names=names, covariance=cov, correlation=corr,
        used=used, weight=np.ones(n_points), residual_range_m=rr, residual_encoder_rad=re,
        misclosure_before_m=mb, misclosure_after_m=ma, incidence_rad=incidence, datum="minimal (test)",
        datum_defects=["scan0 pose (6)"], log=["iteration 1: σ̂0² 5.0", "iteration 2: σ̂0² 1.02"])
    return obs, result, factory, poses0
