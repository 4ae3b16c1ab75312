"""The configuration tree: frozen dataclasses, saved as JSON beside the weights.

Lengths given as fractions are relative to the object's diameter D (the paper sets r "according to the
model diameter"). ``Config.preset("fast" | "paper")`` gives the two presets; command-line overrides go
through ``Config.replace``.
"""
from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from patchvote.errors import ConfigError

__all__ = ["PatchConfig", "NetConfig", "DataConfig", "TrainConfig", "Config", "validate", "apply_settings", "setting_section"]


def _check_value(where: str, value: Any, hint: Any) -> None:
    """Raise ConfigError unless ``value`` fits the type hint: bool, int, float (ints accepted), str,
    tuple[T, ...], tuple[T1, T2] or T | None; numbers finite and >= 0 (every length, count and rate
    here)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):  # e.g. float | None: the first that fits
        if value is None and type(None) in args:
            return
        errors = []
        for h in (a for a in args if a is not type(None)):
            try:
                return _check_value(where, value, h)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0])
    if origin is tuple:
        items = args[:1] * len(value) if len(args) == 2 and args[1] is Ellipsis and isinstance(value, tuple) else args
        if not isinstance(value, tuple) or len(value) != len(items):
            n = "any number of" if args[-1:] == (Ellipsis,) else f"{len(args)}"
            raise ConfigError(f"{where}: expected a list of {n} {args[0].__name__} values, got {value!r}")
        for i, (v, h) in enumerate(zip(value, items)):
            _check_value(f"{where}[{i}]", v, h)
        return
    check = {bool: lambda v: isinstance(v, bool), str: lambda v: isinstance(v, str),
             int: lambda v: isinstance(v, int) and not isinstance(v, bool),
             float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)}.get(hint)
    if check is None:  # a type this check does not know: left to the section's own __post_init__
        return
    if not check(value):
        raise ConfigError(f"{where}: expected {hint.__name__}, got {value!r} ({type(value).__name__})")
    if hint in (int, float) and not (math.isfinite(value) and value >= 0):
        raise ConfigError(f"{where}: expected a finite number >= 0, got {value!r}")


def validate(section: Any) -> None:
    """Check every field of a configuration section against its declared type (see _check_value)."""
    hints = typing.get_type_hints(type(section))
    name = type(section).__name__.removesuffix("Config").lower()
    for f in dataclasses.fields(section):
        _check_value(f"{name}.{f.name}", getattr(section, f.name), hints[f.name])


# Configurations saved by earlier versions: renamed fields, and what an absent field meant then.
RENAMED = {("data", "point_dropout"): "occlusion"}
ABSENT_MEANT = {("net", "hypotheses"): 1, ("train", "bf16"): False}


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
    neighbours: int = 24
    min_points: int = 12

    def __post_init__(self):
        validate(self)
        if self.radius <= 0 or self.points < 1 or self.patches < 1:
            raise ConfigError(f"patch: expected radius > 0, points >= 1 and patches >= 1, got {self}")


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
    hypotheses: int = 4

    def __post_init__(self):
        validate(self)
        if not self.backbone or min(self.backbone + self.head, default=1) < 1:
            raise ConfigError(f"net: expected layer widths >= 1 and at least one backbone layer, got "
                              f"backbone {self.backbone}, head {self.head}")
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
    range; noise: synth depth-noise preset; occlusion: the largest fraction of a view's points that a
    random planar occluder removes."""

    source: str = "views"
    views: int = 240
    model_patches: int = 3000
    distance_mm: tuple[float, float] = (400.0, 1500.0)
    noise: str = "structured-light"
    occlusion: float = 0.5
    val_fraction: float = 0.2

    def __post_init__(self):
        validate(self)
        if self.source not in ("views", "model", "both"):
            raise ConfigError(f"data.source: expected 'views', 'model' or 'both', got '{self.source}'")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation. lr divided by 10 at each epoch of lr_steps; batch: neighbourhoods per step for
    the 'model' source (views are one batch each); relax: the loss weight the losing hypotheses share
    (net.hypotheses > 1); confidence_weight: of the confidence cross-entropy; bf16: the PointNet
    backbone in bfloat16 while training, where the device computes it natively (a CPU with AMX or
    AVX-512 BF16, a GPU that supports it; float32 elsewhere and always when estimating); seed for
    every random choice."""

    epochs: int = 60
    lr: float = 2e-3
    lr_steps: tuple[int, ...] = (40, 52)
    batch: int = 32
    relax: float = 0.05
    confidence_weight: float = 0.5
    bf16: bool = True
    seed: int = 0

    def __post_init__(self):
        validate(self)
        if self.epochs < 1 or self.lr <= 0 or self.batch < 1:
            raise ConfigError(f"train: expected epochs >= 1, lr > 0 and batch >= 1, got {self}")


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
                              head=(1024, 512, 256), hypotheses=1),
                patch=PatchConfig(points=64, neighbours=8),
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
        """The inverse of ``to_dict`` (lists become tuples); a configuration saved before a field was
        renamed or added reads as it meant then (``RENAMED``, ``ABSENT_MEANT``). Raises ConfigError naming
        the section and field that is unknown or of the wrong type."""
        if not isinstance(d, dict):
            raise ConfigError(f"configuration: expected an object of sections, got {type(d).__name__}")
        hints = typing.get_type_hints(Config)
        unknown = set(d) - set(hints)
        if unknown:
            raise ConfigError(f"configuration: unknown sections {sorted(unknown)}")
        sections = {}
        for name, cls in hints.items():
            values = d.get(name, {})
            if not isinstance(values, dict):
                raise ConfigError(f"{name}: expected an object of fields, got {values!r}")
            values = {RENAMED.get((name, k), k): v for k, v in values.items()}
            values = {**{k: v for (sec, k), v in ABSENT_MEANT.items() if sec == name}, **values}
            known = {g.name for g in dataclasses.fields(cls)}
            if set(values) - known:
                raise ConfigError(f"{name}: unknown fields {sorted(set(values) - known)}")
            sections[name] = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
        return Config(**sections)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


def _parse(where: str, text: str, hint: Any) -> Any:
    """The value ``text`` of a ``--set`` names for a field of type ``hint`` (see _check_value)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        items = [t for t in text.split(",") if t.strip()]
        return tuple(_parse(where, t.strip(), args[0] if args[-1:] == (Ellipsis,) else h)
                     for t, h in zip(items, args if args[-1:] != (Ellipsis,) else [args[0]] * len(items)))
    if hint is bool:
        if text.lower() in ("true", "on", "yes", "1"):
            return True
        if text.lower() in ("false", "off", "no", "0"):
            return False
        raise ConfigError(f"{where}: expected true or false, got '{text}'")
    if hint in (int, float):
        try:
            return hint(text)
        except ValueError:
            raise ConfigError(f"{where}: expected {hint.__name__}, got '{text}'") from None
    return text


def setting_section(setting: str) -> str:
    """The first name of a ``section.key=value`` setting (its top-level section or field)."""
    return setting.partition("=")[0].strip().split(".")[0]


def apply_settings(config: Any, settings: list[str] | tuple[str, ...]) -> Any:
    """A copy of the frozen dataclass tree ``config`` with each ``section.key=value`` of ``settings``
    set (``key=value`` for a top-level field; nested sections joined by dots), parsed by the field's
    type and validated by its section. Raises ConfigError naming the setting and the known keys."""
    for setting in settings:
        path, sep, text = setting.partition("=")
        if not sep or not path.strip():
            raise ConfigError(f"--set {setting!r}: expected section.key=value, e.g. search.enabled=false")
        names = path.strip().split(".")

        def put(node: Any, names: list[str], done: str) -> Any:
            known = {f.name for f in dataclasses.fields(node)}
            if names[0] not in known:
                raise ConfigError(f"--set {setting!r}: {type(node).__name__} has no {done + names[0]!r}; it has "
                                  f"{', '.join(sorted(known))}")
            value = getattr(node, names[0])
            if len(names) > 1:
                if not dataclasses.is_dataclass(value):
                    raise ConfigError(f"--set {setting!r}: {done + names[0]!r} is a value, not a section")
                new = put(value, names[1:], f"{done}{names[0]}.")
            elif dataclasses.is_dataclass(value):
                raise ConfigError(f"--set {setting!r}: {done + names[0]!r} is a section; name one of its keys: "
                                  f"{', '.join(f.name for f in dataclasses.fields(value))}")
            else:
                new = _parse(f"--set {path.strip()}", text.strip(), typing.get_type_hints(type(node))[names[0]])
            return dataclasses.replace(node, **{names[0]: new})

        config = put(config, names, "")
    return config
