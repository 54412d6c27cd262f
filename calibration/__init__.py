"""Tank calibration (installed as hippoloc.calibration).

``file`` reads and writes the calibration file that replay and live localization load
(docs/calibration-format.md). Fitting it from a calibration dataset is the calibration command.
"""
