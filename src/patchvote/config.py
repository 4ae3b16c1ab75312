"""The configuration tree: frozen dataclasses, saved as JSON beside the weights.

Lengths given as fractions are relative to the object's diameter D (the paper sets r "according to the
model diameter"). ``Config.preset("fast" | "paper")`` gives the two presets; command-line overrides go
through ``Config.replace``.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from patchvote.errors import ConfigError

__all__ = ["PatchConfig", "NetConfig", "DataConfig", "TrainConfig", "Config"]


@dataclass(frozen=True)
class PatchConfig:
    """PU module and neighbourhoods.

    radius: patch radius r / D; points: n points per patch; patches: m patch centres per object
    segment (scene) or rendered view (training); neighbours: k; min_points: fewer points in the r-ball
    and the patch is dropped.
    """

    radius: float = 0.25
    points: int = 32
    patches: int = 64
    neighbours: int = 8
    min_points: int = 12


@dataclass(frozen=True)
class NetConfig:
    """3DPVNet. backbone: PointNet shared-MLP widths, the last being the feature size (paper 2048);
    fusion: 'wnff' | 'concat' | 'none'; geometry: add each neighbour's position and axes in the centre
    patch's LPCF to its feature before fusion; rotation: 'rot6d' | 'axis-angle' (paper); head: PV MLP
    hidden widths (paper 1024-512-256); hypotheses: poses each patch votes for, M (paper 1), with a
    confidence each when M > 1."""

    backbone: tuple[int, ...] = (64, 128, 256)
    fusion: str = "wnff"
    geometry: bool = True
    rotation: str = "rot6d"
    head: tuple[int, ...] = (512, 256, 128)
    hypotheses: int = 1

    def __post_init__(self):
        if self.fusion not in ("wnff", "concat", "none"):
            raise ConfigError(f"net.fusion: expected 'wnff', 'concat' or 'none', got '{self.fusion}'")
        if self.rotation not in ("rot6d", "axis-angle"):
            raise ConfigError(f"net.rotation: expected 'rot6d' or 'axis-angle', got '{self.rotation}'")
        if self.hypotheses < 1:
            raise ConfigError(f"net.hypotheses: expected at least 1, got {self.hypotheses}")


@dataclass(frozen=True)
class DataConfig:
    """Training patches. source: 'views' (patches cut from rendered, noisy partial views of the
    model), 'model' (the paper's patches of the complete mesh) or 'both'; views: rendered views (split
    4:1 into train/val); model_patches: FPS centres on the complete mesh; distance_mm: camera distance
    range; noise: synth depth-noise preset; point_dropout: max fraction of points dropped per view."""

    source: str = "views"
    views: int = 240
    model_patches: int = 3000
    distance_mm: tuple[float, float] = (400.0, 1500.0)
    noise: str = "structured-light"
    point_dropout: float = 0.2
    val_fraction: float = 0.2

    def __post_init__(self):
        if self.source not in ("views", "model", "both"):
            raise ConfigError(f"data.source: expected 'views', 'model' or 'both', got '{self.source}'")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation. lr divided by 10 at each epoch of lr_steps; batch: neighbourhoods per step for
    the 'model' source (views are one batch each); relax: the loss weight the losing hypotheses share
    (net.hypotheses > 1); confidence_weight: of the confidence cross-entropy; seed for every random
    choice."""

    epochs: int = 60
    lr: float = 2e-3
    lr_steps: tuple[int, ...] = (40, 52)
    batch: int = 32
    relax: float = 0.05
    confidence_weight: float = 0.1
    seed: int = 0


@dataclass(frozen=True)
class Config:
    patch: PatchConfig = field(default_factory=PatchConfig)
    net: NetConfig = field(default_factory=NetConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    @staticmethod
    def preset(name: str) -> "Config":
        if name == "fast":
            return Config()
        if name == "paper":
            return Config(
                net=NetConfig(backbone=(64, 128, 256, 2048), fusion="wnff", geometry=False, rotation="axis-angle",
                              head=(1024, 512, 256)),
                patch=PatchConfig(points=64),
                data=DataConfig(source="model"),
                train=TrainConfig(epochs=600, lr=1e-3, lr_steps=(80, 120), batch=32),
            )
        raise ConfigError(f"preset: expected 'fast' or 'paper', got '{name}'")

    def replace(self, **sections: dict[str, Any]) -> "Config":
        """``cfg.replace(train={"epochs": 5})``: a copy with some fields of some sections changed."""
        out = self
        for name, values in sections.items():
            if not values:
                continue
            section = getattr(out, name)
            unknown = set(values) - {f.name for f in dataclasses.fields(section)}
            if unknown:
                raise ConfigError(f"{name}: unknown fields {sorted(unknown)}")
            out = dataclasses.replace(out, **{name: dataclasses.replace(section, **values)})
        return out

    def with_epochs(self, epochs: int) -> "Config":
        """A copy trained for ``epochs`` epochs, its lr_steps moved in proportion (the same schedule
        shape, shorter or longer)."""
        if epochs < 1:
            raise ConfigError(f"train.epochs: expected at least 1, got {epochs}")
        scale = epochs / self.train.epochs
        return self.replace(train={"epochs": epochs, "lr_steps": tuple(max(1, round(s * scale)) for s in self.train.lr_steps)})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "Config":
        try:
            sections = {}
            for f in dataclasses.fields(Config):
                cls = {"patch": PatchConfig, "net": NetConfig, "data": DataConfig, "train": TrainConfig}[f.name]
                values = dict(d.get(f.name, {}))
                for g in dataclasses.fields(cls):
                    if g.name in values and isinstance(values[g.name], list):
                        values[g.name] = tuple(values[g.name])
                sections[f.name] = cls(**values)
            return Config(**sections)
        except TypeError as e:
            raise ConfigError(f"configuration does not fit this version of patchvote: {e}") from None

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)
