"""HPP: Hybrid-Prediction integrated Planning for autonomous driving."""

__version__ = "0.1.0"
