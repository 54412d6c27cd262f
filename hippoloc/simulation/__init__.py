"""What the sensor simulators (em/simulate.py, acoustic/simulate.py) share: the receiver's paths
and the preparation of an output directory."""
