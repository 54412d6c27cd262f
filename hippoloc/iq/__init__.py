"""I/Q sources: recorded SigMF and raw rtl_sdr .cu8 files, read in bounded-memory blocks.

Live receivers (hippoloc.drivers) produce the same :class:`IQBlock`.
"""

from .blocks import IQBlock
from .readers import Capture, IQRecording, open_cu8, open_sigmf

__all__ = ["IQBlock", "Capture", "IQRecording", "open_cu8", "open_sigmf"]
