"""Recordings of axis and deflection as MCAP files (docs/design.md §6).

:class:`~feedvib.recording.writer.RecordingWriter` writes them (off the control thread),
:func:`~feedvib.recording.reader.load_recording` reads them into pandas DataFrames, and
:mod:`~feedvib.recording.recover`, :mod:`~feedvib.recording.inspect` and
:mod:`~feedvib.recording.export` repair, summarise and convert them. The channel contract is
in :mod:`feedvib.recording.schema`.
"""

from feedvib.recording.reader import Recording, load_recording
from feedvib.recording.writer import RecordingWriter

__all__ = ["Recording", "RecordingWriter", "load_recording"]
