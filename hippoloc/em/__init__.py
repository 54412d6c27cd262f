"""EM (received signal strength) localization: the range model, RSS extraction from I/Q,
the measurement model and the I/Q simulator."""
