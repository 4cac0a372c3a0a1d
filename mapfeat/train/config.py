"""Training configuration: a frozen dataclass tree loaded from TOML.

A config file has the sections ``[data]``, ``[split]``, ``[model]``, ``[objective]`` and
``[trainer]`` (every key optional, defaults below), plus the top-level strings ``name``
and ``description``. Unknown keys and values of the wrong type are rejected with one
:class:`~mapfeat.errors.ConfigError` line naming the file and key, before anything is
trained. :func:`dump_config` writes a config back as TOML (``load(dump(c)) == c``).

Overrides (used by ``mapfeat demo`` and ``mapfeat train --set``) are nested or dotted
dicts merged over the file, e.g. ``{"trainer.epochs": 1, "data": {"max_drivelets": 64}}``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mapfeat.errors import ConfigError

__all__ = [
    "DataConfig",
    "SplitConfig",
    "ModelConfig",
    "ObjectiveConfig",
    "TrainerConfig",
    "TrainConfig",
    "load_config",
    "config_from_dict",
    "config_to_dict",
    "dump_config",
    "parse_overrides",
    "DEMO_OVERRIDES",
    "QUICK_OVERRIDES",
]


@dataclass(frozen=True)
class DataConfig:
    """What a drivelet holds and how inputs are encoded (see docs/train.md).

    Attributes
    ----------
    drivelet_steps
        O, consecutive prediction steps per drivelet.
    frames_per_step
        k, camera frames (one per 0.1 s step) each prediction sees.
    history_steps
        Steps of map-feature history for categories 1–4 (20 = 2 s).
    step_s
        The grid step of the store (0.1 s, f = 10 Hz).
    horizon_s
        Prediction horizon of the main head (0.5 s).
    horizon2_s
        Horizon of the second head (1 s); 0 disables it.
    camera
        Camera name in the ``frames`` table; empty: the first camera by name.
    image_width, image_height
        Frames are resized to this size (pixels) when a drive is loaded.
    grayscale
        Decode frames as one grey channel instead of RGB.
    route_map_size
        Side of the rendered route-map image (pixels).
    route_map_extent_m
        Side of the square the route map covers (metres).
    other_roads_encoding
        Fixed-width encoding of ``other_roads_heading_deg``: ``"nearest_straight"`` (the
        other road whose heading is closest to 0°) or ``"circular_mean"``.
    stride
        Steps between the starts of two training drivelets (1: every step).
    max_drivelets
        Keep at most this many drivelets per split (evenly spaced); 0 keeps all.
    graph
        Road-graph folder for the route-map branch (``--graph`` overrides it).
    """

    drivelet_steps: int = 5
    frames_per_step: int = 3
    history_steps: int = 20
    step_s: float = 0.1
    horizon_s: float = 0.5
    horizon2_s: float = 1.0
    camera: str = ""
    image_width: int = 64
    image_height: int = 32
    grayscale: bool = False
    route_map_size: int = 32
    route_map_extent_m: float = 96.0
    other_roads_encoding: str = "nearest_straight"
    stride: int = 1
    max_drivelets: int = 0
    graph: str = ""

    @property
    def horizon_steps(self) -> int:
        return round(self.horizon_s / self.step_s)

    @property
    def horizon2_steps(self) -> int:
        return round(self.horizon2_s / self.step_s)

    @property
    def horizons(self) -> tuple[int, ...]:
        """Prediction horizons in steps (the main one first)."""
        h2 = self.horizon2_steps
        return (self.horizon_steps,) if h2 <= 0 else (self.horizon_steps, h2)


@dataclass(frozen=True)
class SplitConfig:
    """Deterministic split by drive: drives ordered by a seeded hash of their id.

    Attributes
    ----------
    seed
        Salt of the hash.
    val_fraction, test_fraction
        Shares of drives held out (each at least one drive when there are enough).
    """

    seed: int = 0
    val_fraction: float = 0.2
    test_fraction: float = 0.2


@dataclass(frozen=True)
class ModelConfig:
    """Branches and sizes of the driving model (see docs/train.md).

    Attributes
    ----------
    camera, route_map, map_features
        Switch each input branch on or off.
    cnn_channels, cnn_blocks
        Camera ResNet: channels and basic blocks per stage (the default is small;
        ``[64, 128, 256, 512]`` with ``[3, 4, 6, 3]`` is ResNet-34-like).
    cnn_stem_stride
        Stride of the 3×3 stem convolution.
    cnn_stem_pool
        A 2×2 max pool after the stem (as in ResNet), halving the image once more.
    route_channels
        Channels of the route-map CNN stages (each halves the image).
    lstm_hidden
        Hidden units of the LSTM over categories 1–4.
    fc_width, fc_layers
        The fully connected net over categories 5–6 (3 × 10).
    fusion_width
        Width of the fusion layer before the two heads.
    dropout
        Dropout before the heads.
    """

    camera: bool = True
    route_map: bool = False
    map_features: bool = False
    cnn_channels: tuple[int, ...] = (16, 32, 64)
    cnn_blocks: tuple[int, ...] = (1, 1, 1)
    cnn_stem_stride: int = 2
    cnn_stem_pool: bool = True
    route_channels: tuple[int, ...] = (8, 16, 32)
    lstm_hidden: int = 20
    fc_width: int = 10
    fc_layers: int = 3
    fusion_width: int = 64
    dropout: float = 0.0


@dataclass(frozen=True)
class ObjectiveConfig:
    """Accuracy, comfort and human-likeness terms (paper Eq. 1–6; units in docs/train.md).

    Attributes
    ----------
    loss
        ``"smoothl1"`` or ``"l1"`` for the accuracy term.
    lambda_speed
        λ, weight of speed against steering.
    comfort
        Add the comfort term Σ|second difference| / (1/f)².
    zeta1
        ζ1, weight of the comfort term.
    human_like
        Add the adversarial term −log D(B̂) and train the discriminator.
    zeta2
        ζ2, weight of the adversarial term.
    units
        ``"normalised"`` (z-scored targets, the default) or ``"physical"`` (deg, km/h).
    horizon2_weight
        Weight of the 1 s head in the accuracy term.
    d_width
        Hidden width of the 3-layer discriminator.
    d_lr
        Adam learning rate of the discriminator.
    """

    loss: str = "smoothl1"
    lambda_speed: float = 1.0
    comfort: bool = False
    zeta1: float = 0.1
    human_like: bool = False
    zeta2: float = 1.0
    units: str = "normalised"
    horizon2_weight: float = 1.0
    d_width: int = 10
    d_lr: float = 1e-4


@dataclass(frozen=True)
class TrainerConfig:
    """Optimisation and bookkeeping.

    Attributes
    ----------
    epochs
        Passes over the training drivelets.
    batch_size
        Drivelets per step.
    lr
        Adam learning rate of the driving model.
    weight_decay
        Adam weight decay.
    seed
        Seed of torch, numpy and the data order (recorded in the run).
    num_workers
        DataLoader worker processes (0: in the main process).
    max_steps_per_epoch
        Stop an epoch after this many optimisation steps; 0: the whole epoch.
    log_every
        Write a JSON line every this many steps.
    device
        ``"auto"`` (CUDA when present, else CPU), ``"cpu"`` or ``"cuda"``.
    threads
        torch CPU threads; 0 (auto): torch's default, or 1 when the machine is busy
        (load average ≥ ¾ of the cores; so auto is not reproducible from run to run:
        set a count for bit-identical runs), where OpenMP spin-waiting makes more threads
        much slower.
    """

    epochs: int = 1
    batch_size: int = 16
    lr: float = 1e-4
    weight_decay: float = 0.0
    seed: int = 0
    num_workers: int = 0
    max_steps_per_epoch: int = 0
    log_every: int = 10
    device: str = "auto"
    threads: int = 0


@dataclass(frozen=True)
class TrainConfig:
    """The whole training configuration (one TOML file)."""

    name: str = ""
    description: str = ""
    data: DataConfig = field(default_factory=DataConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)

    def replace(self, overrides: dict[str, Any]) -> TrainConfig:
        """A copy with ``overrides`` (nested or dotted keys) applied and validated."""
        merged = _merge(config_to_dict(self), _nest(overrides, "<overrides>"))
        return config_from_dict(merged, source="<overrides>")


# Starting sizes for `mapfeat demo` (minutes on a laptop CPU) and `--quick` (seconds,
# tests); the demo applies DEMO_SIZE.train_overrides on top (400 steps, all drivelets;
# docs/evaluate.md, "The demo"). In so few steps the paper's lr 1e-4 learns nothing
# measurable (model 5's speed error on the benchmark store: 20.5 km/h at 1e-4, 8.8 at
# 1e-3, 20.8 for the training mean), so both sizes raise the learning rate.
DEMO_OVERRIDES: dict[str, Any] = {
    "trainer.epochs": 1,
    "trainer.max_steps_per_epoch": 150,
    "trainer.lr": 1e-3,
    "data.max_drivelets": 3000,
}
QUICK_OVERRIDES: dict[str, Any] = {
    "trainer.epochs": 1,
    "trainer.max_steps_per_epoch": 4,
    "trainer.batch_size": 8,
    "trainer.lr": 1e-3,
    "data.max_drivelets": 64,
}

_SECTIONS: dict[str, type] = {
    "data": DataConfig,
    "split": SplitConfig,
    "model": ModelConfig,
    "objective": ObjectiveConfig,
    "trainer": TrainerConfig,
}


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Read, merge ``overrides`` into, and validate a TOML training config.

    Parameters
    ----------
    path
        The TOML file.
    overrides
        Nested or dotted keys applied over the file (e.g. ``{"trainer.epochs": 1}``).

    Returns
    -------
    TrainConfig
        The validated configuration.

    Raises
    ------
    ConfigError
        Unreadable TOML, unknown keys, wrong types or impossible shapes (one line).
    """
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read config: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    if overrides:
        raw = _merge(raw, _nest(overrides, str(p)))
    return config_from_dict(raw, source=str(p))


def config_from_dict(raw: dict[str, Any], source: str = "<config>") -> TrainConfig:
    """Build and validate a :class:`TrainConfig` from a nested dict (TOML form)."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: a config is a table of sections")
    top: dict[str, Any] = {}
    for key, value in raw.items():
        if key in _SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: [{key}] must be a table, got {value!r}")
            top[key] = _build(_SECTIONS[key], value, source, key)
        elif key in ("name", "description"):
            if not isinstance(value, str):
                raise ConfigError(f"{source}: {key} must be a string, got {value!r}")
            top[key] = value
        else:
            known = ", ".join(["name", "description", *(f"[{s}]" for s in _SECTIONS)])
            raise ConfigError(f"{source}: unknown key {key!r} (known: {known})")
    cfg = TrainConfig(**top)
    validate_config(cfg, source)
    return cfg


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """The nested-dict (TOML) form of a config."""
    return dataclasses.asdict(cfg)


def dump_config(cfg: TrainConfig, path: str | Path | None = None) -> str:
    """Write ``cfg`` as TOML; returns the text and writes it to ``path`` when given."""
    text = _to_toml(config_to_dict(cfg))
    if path is not None:
        p = Path(path)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(p)
    return text


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """Parse ``["trainer.epochs=2", "model.camera=false"]`` (values as TOML) into a dict."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value.strip()  # a bare word is a string
    return out


# --------------------------------------------------------------------------- validation


def validate_config(cfg: TrainConfig, source: str = "<config>") -> None:
    """Reject impossible values and shapes with one ConfigError line."""
    d, m, o, t, s = cfg.data, cfg.model, cfg.objective, cfg.trainer, cfg.split

    def bad(msg: str) -> None:
        raise ConfigError(f"{source}: {msg}")

    for name in ("drivelet_steps", "frames_per_step", "history_steps", "stride"):
        if getattr(d, name) < 1:
            bad(f"[data] {name} must be >= 1, got {getattr(d, name)}")
    if not (d.step_s > 0 and math.isfinite(d.step_s)):
        bad(f"[data] step_s must be > 0, got {d.step_s}")
    for name in ("horizon_s", "horizon2_s"):
        v = getattr(d, name)
        steps = v / d.step_s
        if v < 0 or abs(steps - round(steps)) > 1e-6:
            bad(f"[data] {name} = {v} is not a non-negative multiple of step_s = {d.step_s}")
    if d.horizon_steps < 1:
        bad(f"[data] horizon_s must be at least one step ({d.step_s} s)")
    if d.max_drivelets < 0:
        bad(f"[data] max_drivelets must be >= 0, got {d.max_drivelets}")
    if d.other_roads_encoding not in ("nearest_straight", "circular_mean"):
        bad(
            f"[data] other_roads_encoding must be 'nearest_straight' or 'circular_mean', "
            f"got {d.other_roads_encoding!r}"
        )
    if not (m.camera or m.route_map or m.map_features):
        bad("[model] at least one of camera, route_map, map_features must be true")
    if m.camera:
        if len(m.cnn_channels) == 0 or len(m.cnn_channels) != len(m.cnn_blocks):
            bad(
                f"[model] cnn_channels {m.cnn_channels} and cnn_blocks {m.cnn_blocks} "
                "must be non-empty and of the same length"
            )
        if min(m.cnn_channels) < 1 or min(m.cnn_blocks) < 1 or m.cnn_stem_stride < 1:
            bad("[model] cnn_channels, cnn_blocks and cnn_stem_stride must be >= 1")
        down = m.cnn_stem_stride * (2 if m.cnn_stem_pool else 1) * 2 ** (len(m.cnn_channels) - 1)
        if min(d.image_width, d.image_height) < down:
            bad(
                f"[data] image {d.image_width}x{d.image_height} is smaller than the camera "
                f"CNN's downsampling ({down}x); enlarge the image or use fewer stages"
            )
    if m.route_map:
        if len(m.route_channels) == 0 or min(m.route_channels) < 1:
            bad(f"[model] route_channels must be non-empty and positive, got {m.route_channels}")
        if d.route_map_size < 2 ** len(m.route_channels):
            bad(
                f"[data] route_map_size {d.route_map_size} is smaller than the route CNN's "
                f"downsampling ({2 ** len(m.route_channels)}x)"
            )
        if not d.route_map_extent_m > 0:
            bad(f"[data] route_map_extent_m must be > 0, got {d.route_map_extent_m}")
    if m.map_features and (m.lstm_hidden < 1 or m.fc_width < 1 or m.fc_layers < 1):
        bad("[model] lstm_hidden, fc_width and fc_layers must be >= 1")
    if m.fusion_width < 1 or not 0 <= m.dropout < 1:
        bad("[model] fusion_width must be >= 1 and dropout in [0, 1)")
    if o.loss not in ("smoothl1", "l1"):
        bad(f"[objective] loss must be 'smoothl1' or 'l1', got {o.loss!r}")
    if o.units not in ("normalised", "physical"):
        bad(f"[objective] units must be 'normalised' or 'physical', got {o.units!r}")
    if o.comfort and d.drivelet_steps < 3:
        bad(f"[objective] comfort needs drivelet_steps >= 3, got {d.drivelet_steps}")
    for name in ("lambda_speed", "zeta1", "zeta2", "horizon2_weight"):
        if getattr(o, name) < 0:
            bad(f"[objective] {name} must be >= 0, got {getattr(o, name)}")
    if o.d_width < 1 or not o.d_lr > 0:
        bad("[objective] d_width must be >= 1 and d_lr > 0")
    if t.epochs < 1 or t.batch_size < 1:
        bad("[trainer] epochs and batch_size must be >= 1")
    if not t.lr > 0 or t.weight_decay < 0:
        bad("[trainer] lr must be > 0 and weight_decay >= 0")
    if t.num_workers < 0 or t.max_steps_per_epoch < 0 or t.log_every < 1 or t.threads < 0:
        bad("[trainer] num_workers, max_steps_per_epoch, threads >= 0 and log_every >= 1")
    if t.device not in ("auto", "cpu", "cuda"):
        bad(f"[trainer] device must be 'auto', 'cpu' or 'cuda', got {t.device!r}")
    if not (0 <= s.val_fraction < 1 and 0 <= s.test_fraction < 1):
        bad("[split] val_fraction and test_fraction must be in [0, 1)")
    if s.val_fraction + s.test_fraction >= 1:
        bad("[split] val_fraction + test_fraction must be < 1 (some drives must train)")


# --------------------------------------------------------------------------- helpers


def _build(cls: type, values: dict[str, Any], source: str, section: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs: dict[str, Any] = {}
    for key, value in values.items():
        if key not in hints:
            raise ConfigError(
                f"{source}: unknown key {key!r} in [{section}] (known: {', '.join(names)})"
            )
        kwargs[key] = _coerce(hints[key], value, f"{source}: [{section}] {key}")
    return cls(**kwargs)


def _coerce(tp: Any, value: Any, where: str) -> Any:
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    if typing.get_origin(tp) is tuple:
        inner = typing.get_args(tp)[0]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        return tuple(_coerce(inner, v, where) for v in value)
    raise ConfigError(f"{where}: unsupported type {tp}")  # pragma: no cover


def _nest(overrides: dict[str, Any], source: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        if isinstance(value, dict):
            value = _nest(value, source)
        parts = key.split(".")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{source}: override {key!r} conflicts with another key")
        if isinstance(value, dict) and isinstance(node.get(parts[-1]), dict):
            node[parts[-1]] = _merge(node[parts[-1]], value)
        else:
            node[parts[-1]] = value
    return out


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ConfigError(f"cannot write non-finite number {value!r} to TOML")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # JSON strings are TOML basic strings
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ConfigError(f"cannot write {type(value).__name__} {value!r} to TOML")


def _to_toml(d: dict[str, Any]) -> str:
    """A tiny TOML writer for one level of scalars plus one level of tables."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for key, table in d.items():
        if isinstance(table, dict):
            lines.append("")
            lines.append(f"[{key}]")
            for k, v in table.items():
                if isinstance(v, dict):
                    raise ConfigError(f"cannot write nested table [{key}.{k}] to TOML")
                lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"
