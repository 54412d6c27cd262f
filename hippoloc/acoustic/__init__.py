"""Acoustic one-way TDOA localization (thesis 3.2): burst designs, the speed of sound, audio
readers, the acoustic simulator, TDOA extraction and the hyperbolic measurement model."""
