"""The face's writers: what a job's result becomes on disk.

Jobs (:func:`~rcmsnake.simulation.loop.run_simulation`, :func:`~rcmsnake.planning.reach.reach`,
:func:`~rcmsnake.simulation.sweep.run_sweep`) return results and write nothing; this package
writes them. The CLI, the API helpers and a study runner call it; ``planning`` and
``simulation`` never import it.

- ``directory``: :class:`OutputDirectory` (atomic: complete or not there) and :func:`write_json`;
- ``runs``: :func:`simulate` (job + files), :func:`write_simulation`, :func:`write_outputs`,
  :func:`write_figures`, :func:`write_trajectory_csv`, :func:`require_outputs`;
- ``reach``: :func:`write_reach`; ``sweeps``: :func:`sweep`, :func:`write_sweep`,
  :func:`write_sweep_lesion_npz`;
- ``feedback``: :class:`StderrReporter`, the phases and progress on stderr.
"""

from .directory import OutputDirectory, write_json
from .feedback import StderrReporter
from .reach import REACH_FILES, write_reach
from .runs import (
    OUTPUT_FILES,
    require_outputs,
    simulate,
    write_figures,
    write_outputs,
    write_simulation,
    write_trajectory_csv,
)
from .sweeps import KNOWN_FILES, SWEEP_FILES, sweep, write_sweep, write_sweep_files, write_sweep_lesion_npz

__all__ = [
    "KNOWN_FILES", "OUTPUT_FILES", "REACH_FILES", "SWEEP_FILES", "OutputDirectory", "StderrReporter",
    "require_outputs", "simulate", "sweep", "write_figures", "write_json", "write_sweep_lesion_npz",
    "write_outputs", "write_reach", "write_simulation", "write_sweep", "write_sweep_files",
    "write_trajectory_csv",
]
