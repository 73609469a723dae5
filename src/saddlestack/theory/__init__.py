"""Theory of CMB critical points and stacks: expected statistics of Gaussian fields."""
from .points import KINDS, HessianMoments, PointStatistics, hessian_moments, point_counts

__all__ = ["KINDS", "HessianMoments", "PointStatistics", "hessian_moments", "point_counts"]
