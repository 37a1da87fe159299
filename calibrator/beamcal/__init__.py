"""beamcal: calibration of a spinning multi-beam lidar (Velodyne HDL-64E S2) after
Glennie & Lichti (2010), and the float64 reference model that the firmware is tested against."""

__version__ = "0.1.0"
