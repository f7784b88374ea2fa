"""GPS/INS navigation (paper section III): telemetry samples and the EKF. Pure."""

from service.navigation.ekf import EkfConfig, GpsEkf, Pose, region_radius
from service.navigation.wind import WindEstimator
from service.navigation.samples import (
    AirspeedSample,
    AttitudeSample,
    GlobalPositionSample,
    GpsSample,
    ImuSample,
    ScanSample,
)

__all__ = [
    "EkfConfig",
    "GpsEkf",
    "Pose",
    "region_radius",
    "AttitudeSample",
    "GlobalPositionSample",
    "GpsSample",
    "ImuSample",
    "ScanSample",
    "AirspeedSample",
    "WindEstimator",
]
