"""The BOP benchmark's formats: dataset files (``io``), the frame iterator (``dataset``) and the
results CSV (``results``)."""
from patchvote.bop.dataset import BopDataset, Frame, Instance
from patchvote.bop.results import ResultRow, ResultsAppender, read_results, write_results

__all__ = ["BopDataset", "Frame", "Instance", "ResultRow", "ResultsAppender", "read_results", "write_results"]
