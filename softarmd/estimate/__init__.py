"""Configuration estimation: mocap poses -> (phi, theta) and rates."""

from softarmd.estimate.estimator import ConfigurationEstimator

__all__ = ["ConfigurationEstimator"]
