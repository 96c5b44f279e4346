"""Studies: many reach and sweep jobs over a cohort of lesions and a set of designs, run on
Dask distributed (``rcmsnake study``; README "Studies").

The parts, one job each: :mod:`.spec` reads and checks a study file; :mod:`.jobs` expands
it into jobs named by the hash of their inputs; :mod:`.work` runs one job on a worker (the
engine only: no matplotlib, no writers); :mod:`.runner` drives Dask and the progress bar;
:mod:`.table` keeps the rows on disk as jobs finish; :mod:`.figures` and :mod:`.report`
summarise; :mod:`.face` puts them in order. Dask and pyarrow are the ``[study]`` extra,
imported only when a study runs.
"""

from __future__ import annotations

from .face import StudyResult, run_study
from .jobs import Expansion, Job, expand
from .spec import StudySpec, load_study

__all__ = ["Expansion", "Job", "StudyResult", "StudySpec", "expand", "load_study", "run_study"]
