"""An example plugin of hybridforce: one feature, one estimator, one network."""

__version__ = "0.1.0"
