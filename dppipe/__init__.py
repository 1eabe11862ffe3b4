"""dppipe: egocentric human-hand videos to a dexterous robot-hand point policy."""

__version__ = "0.1.0"
