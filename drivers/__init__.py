"""Hardware adapters (installed as hippoloc.drivers).

Each adapter imports its hardware library (pyrtlsdr, sounddevice, python-can, pymavlink)
inside the function or class that needs it, never at module level, so that the core and the
tests run on machines without the hardware or the libraries. Adapters produce the same block
types as the file readers (hippoloc.iq.IQBlock), so everything downstream is tested on
recorded data.
"""
