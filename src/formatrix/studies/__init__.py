"""Studies: many runs of one scenario (sampled factors, grids, perturbed starts), each run's
outcome classified, run as chunks on Dask and written to a Parquet dataset (``docs/studies.md``)."""

from .outcome import OUTCOMES, Tolerances, aligned_error, classify, convergence_time, run_metrics, shape_errors
from .spec import MAX_RUNS, Factor, Study, list_studies, load_study, study_from_dict
from .execute import COLUMNS, StudyRun, read_table, run_chunk, run_study

__all__ = ["OUTCOMES", "Tolerances", "aligned_error", "classify", "convergence_time", "run_metrics",
           "shape_errors", "MAX_RUNS", "Factor", "Study", "list_studies", "load_study", "study_from_dict",
           "COLUMNS", "StudyRun", "read_table", "run_chunk", "run_study"]
