"""The methods' names, one list for the estimator, the bench and the command line (light: it imports
nothing, so the CLI can offer them without loading torch).

'3dpvnet': the network's hypotheses through the back-end (``patchvote.pipeline``); '3dpvnet-classic':
the paper's ICP of its clusters instead; 'ppf', 'fpfh': the baselines in their classic form;
'ppf-backend', 'fpfh-backend': their hypotheses through the back-end.
"""
from __future__ import annotations

__all__ = ["METHODS", "CLASSIC", "uses_checkpoints"]

METHODS = ("3dpvnet", "3dpvnet-classic", "ppf", "fpfh", "ppf-backend", "fpfh-backend")
CLASSIC = ("3dpvnet-classic", "ppf", "fpfh")  # none of the back-end's stages, only its score


def uses_checkpoints(method: str) -> bool:
    """Whether ``method`` runs 3DPVNet's networks (its source: a checkpoints folder)."""
    return method in ("3dpvnet", "3dpvnet-classic")
