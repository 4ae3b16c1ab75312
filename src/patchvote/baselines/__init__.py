"""Classical pose estimation baselines behind the PoseEstimator interface: PPF (OpenCV, Drost et al.
2010) and FPFH + RANSAC (Open3D), both refined with the ICP of ``patchvote.refine``."""
from patchvote.baselines.fpfh import FPFHConfig, FPFHEstimator
from patchvote.baselines.ppf import PPFConfig, PPFEstimator

__all__ = ["PPFConfig", "PPFEstimator", "FPFHConfig", "FPFHEstimator"]
