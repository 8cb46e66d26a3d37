"""pblfusion: smartphone video + uncalibrated IMU fusion for biomechanics."""

__version__ = "0.1.0"
