"""The files a run writes and what reads them back: VTU, CSV and checkpoints (``output``), the output folder's rules
(``rundir``), progress, frames (``render``, ``annotate``, ``frames``), the figures of a finished run (``analysis``)
and the report comparing runs (``report``)."""
