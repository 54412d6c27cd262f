"""From estimates to commands: differential flatness (eqs. 2.11-2.19), geometric tracking on
SO(3) (eqs. 2.20-2.24), RHSC path following (eqs. 2.26-2.38), the ALOS baseline, reference
trajectories and waypoint paths, and the closed loops that join them to a vehicle."""
