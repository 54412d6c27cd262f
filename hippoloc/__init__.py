"""hippoloc: localization and control toolkit for micro underwater vehicles.

Data flow (see DESIGN.md): source -> timestamped sample blocks -> extractor -> measurements
-> estimator (EKF, PF) -> estimates -> sinks.
"""

__version__ = "0.1.0"
