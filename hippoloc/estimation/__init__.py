"""Estimators (EKF, particle filter) and accuracy bounds (CRLB) shared by every sensor."""
