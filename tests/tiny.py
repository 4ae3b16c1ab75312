"""The tiny 3DPVNet configuration of the test suite: a small network trained for a moment (seconds;
its votes are poor, its shapes and files are real). One hypothesis per patch: an untrained head's
four hypotheses share each patch's weight evenly, and such scattered votes rarely form a cluster, while
the tests that use this network are about files, resumption and errors, not about votes."""
from __future__ import annotations

from patchvote.config import Config

TINY = dict(patch={"radius": 0.3, "points": 32, "patches": 24, "neighbours": 4},
            net={"backbone": (16, 32), "head": (64, 32), "hypotheses": 1},
            data={"views": 10, "distance_mm": (500.0, 700.0)},
            train={"epochs": 3, "lr_steps": (100,)})


def tiny(**over) -> Config:
    """The fast preset with TINY's sizes, then ``over`` (as Config.replace)."""
    return Config.preset("fast").replace(**TINY).replace(**over)
