"""Trainer, run folder, and inference.

A run folder (``--out RUN``) holds everything evaluation needs:

- ``config.toml``: the full config (defaults filled in), loadable by :func:`load_config`;
- ``run.json``: store and graph paths, seeds, device, versions, drivelet counts;
- ``split.json``: ``{"train": [...], "val": [...], "test": [...]}`` drive ids;
- ``norm.json``: target mean/std from the training split;
- ``log.jsonl``: one JSON object a line (``event`` = ``start``, ``step``, ``epoch``);
- ``checkpoints/epoch_XXX.pt``: state dicts only (``torch.load(weights_only=True)``).

Every file is written to a temporary name and renamed. A fresh run first marks its folder
(``.mapfeat-output.json``, see :mod:`mapfeat._outdir`) and writes ``config.toml``. One whose
training fails before its first checkpoint leaves no folder behind; one killed before it
leaves a folder that a plain re-run or ``--resume`` (with no ``--config``: the folder's own)
starts afresh. After the first checkpoint, ``--resume`` continues from the last complete
epoch (the data order of epoch e is seeded by ``seed`` and e, so
a resumed run sees the same batches as an uninterrupted one).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mapfeat._outdir import check_output_dir, claim_output_dir, read_marker, release_output_dir
from mapfeat.errors import CheckpointError, ConfigError, InputError, StoreError
from mapfeat.train.config import TrainConfig, dump_config, load_config

__all__ = [
    "train",
    "train_step",
    "set_threads",
    "load_run",
    "predict",
    "checkpoint_path",
    "latest_checkpoint",
]

_RUN_VERSION = 1
#: What a run folder holds; a folder with only these and our marker, but no checkpoint
#: yet (a run killed early), may be started afresh.
_RUN_ENTRIES = ("config.toml", "run.json", "split.json", "norm.json", "log.jsonl", "checkpoints")
_RUN_WHAT = "mapfeat run folder"


def checkpoint_path(run_dir: str | Path, epoch: int) -> Path:
    """``RUN/checkpoints/epoch_XXX.pt`` for ``epoch`` (1-based)."""
    return Path(run_dir) / "checkpoints" / f"epoch_{epoch:03d}.pt"


def latest_checkpoint(run_dir: str | Path) -> tuple[int, Path] | None:
    """The last complete epoch and its checkpoint, or None."""
    ck = sorted((Path(run_dir) / "checkpoints").glob("epoch_*.pt"))
    if not ck:
        return None
    return int(ck[-1].stem.split("_")[1]), ck[-1]


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    tmp.replace(path)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: missing (not a complete training run)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON: {exc}") from None
    except OSError as exc:
        raise InputError(f"{path}: unreadable: {exc.strerror or exc}") from None


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _read_norm(path: Path) -> dict:
    """``norm.json``, checked: a finite mean and a positive finite std per target."""
    norm = _read_json(path)
    for name in ("steering_deg", "speed_kmh"):
        v = norm.get(name) if isinstance(norm, dict) else None
        if not (isinstance(v, dict) and _finite(v.get("mean")) and _finite(v.get("std"))):
            raise CheckpointError(
                f"{path}: not a normalisation file: needs {name!r} with a finite mean and std"
            )
        if v["std"] <= 0:
            raise CheckpointError(f"{path}: {name} std must be positive, got {v['std']}")
    return norm


def _read_split(path: Path) -> dict[str, list[str]]:
    """``split.json``, checked: train/val/test lists of drive ids."""
    split = _read_json(path)
    ok = isinstance(split, dict) and all(
        isinstance(split.get(k), list) and all(isinstance(d, str) for d in split[k])
        for k in ("train", "val", "test")
    )
    if not ok:
        raise CheckpointError(f"{path}: not a split file: needs train, val and test drive-id lists")
    return split


def _load_checkpoint(path: Path, dev) -> dict:
    """A checkpoint's state dicts, or a one-line CheckpointError.

    Only tensors and plain containers are unpickled (``weights_only=True``); a file that
    is truncated, corrupt or holds anything else is refused as such.
    """
    import torch

    try:
        state = torch.load(path, map_location=dev, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: checkpoint not found") from None
    except Exception as exc:  # torch's own text would advise unpickling arbitrary code
        raise CheckpointError(
            f"{path}: not a readable mapfeat checkpoint ({type(exc).__name__}: truncated, "
            "corrupt, or holding more than tensors); train again or resume from another epoch"
        ) from None
    if not (
        isinstance(state, dict)
        and isinstance(state.get("model"), dict)
        and isinstance(state.get("global_step"), int)
    ):
        raise CheckpointError(f"{path}: not a mapfeat checkpoint (no model state or step)")
    return state


def _load_state(module, state: Any, path: Path, part: str) -> None:
    """``module.load_state_dict(state)`` with a one-line error on a mismatch."""
    try:
        module.load_state_dict(state)
    except Exception as exc:  # missing/unexpected keys, shape mismatch, not a dict
        first = " ".join(str(exc).split())[:200]
        raise CheckpointError(
            f"{path}: {part} state does not fit the run's config.toml: {first}"
        ) from None


def _device(name: str):
    import torch

    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device 'cuda' requested but CUDA is not available")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def _renderer(cfg: TrainConfig, graph: str | Path | None):
    """Load the road graph and a route-map renderer when the branch is on."""
    if not cfg.model.route_map:
        return None, None
    gdir = graph or cfg.data.graph
    if not gdir:
        raise ConfigError("the route-map branch needs a road graph: pass --graph DIR")
    gdir = Path(gdir).resolve()
    if not gdir.is_dir():
        raise InputError(f"{gdir}: graph folder not found")
    from mapfeat.graph import RoadGraph
    from mapfeat.train.routemap import RouteMapRenderer

    g = RoadGraph.load(gdir)
    return RouteMapRenderer(g, cfg.data.route_map_size, cfg.data.route_map_extent_m), gdir


def set_threads(requested: int = 0) -> int:
    """Set torch's CPU threads and return the count in use.

    ``requested > 0`` is used as is. ``0`` (auto) keeps torch's default unless the
    machine is busy (1-minute load average at least ¾ of the usable cores), where it
    uses one thread: on an oversubscribed machine OpenMP threads spin-wait for each
    other and a step can get ten times slower than with one thread.
    """
    import torch

    if requested > 0:
        torch.set_num_threads(requested)
    else:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
        try:
            busy = os.getloadavg()[0] >= 0.75 * cores
        except OSError:
            busy = False
        if busy:
            torch.set_num_threads(1)
    return torch.get_num_threads()


def _store_path(store) -> str | None:
    """The store directory as an absolute path (None for a bare DuckDB connection)."""
    from mapfeat.store import Store

    if isinstance(store, str | os.PathLike):
        store = Store(store)
    if not isinstance(store, Store):
        return None
    return store.uri if store.remote is not None else str(Path(store.root).resolve())


def _comparable(cfg: TrainConfig) -> TrainConfig:
    return cfg.replace({"trainer.epochs": 1, "trainer.device": "auto", "data.graph": ""})


def _to(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _collate(x):
    """The dataset batches itself (``__getitems__``); pass the dict through."""
    if isinstance(x, dict):
        return x
    from torch.utils.data import default_collate

    return default_collate(x)


def train_step(model, disc, opt_g, opt_d, objective, batch: dict) -> dict[str, float]:
    """One optimisation step: D on (B, B̂ detached) when present, then G on its objective.

    Parameters
    ----------
    model, disc
        Generator and discriminator (``disc`` may be None).
    opt_g, opt_d
        Their optimisers.
    objective
        The :class:`~mapfeat.train.objective.Objective`.
    batch
        A batch of drivelets on the model's device.

    Returns
    -------
    dict
        ``loss`` (G's total), ``accuracy``, ``comfort``/``human`` when on, ``d_loss``.
    """
    target = batch["target"]
    pred = model(batch)
    row: dict[str, float] = {}
    if disc is not None:
        d_loss = objective.discriminator_terms(pred, target, disc)
        opt_d.zero_grad(set_to_none=True)
        d_loss.backward()
        opt_d.step()
        row["d_loss"] = float(d_loss.detach())
    terms = objective.generator_terms(pred, target, disc)
    opt_g.zero_grad(set_to_none=True)
    terms["total"].backward()
    opt_g.step()
    if disc is not None:
        opt_d.zero_grad(set_to_none=True)  # G's backward left gradients in D
    row.update({("loss" if k == "total" else k): float(v.detach()) for k, v in terms.items()})
    return row


class _Log:
    def __init__(self, path: Path) -> None:
        self.path = path

    def write(self, **row: Any) -> None:
        row = {k: (float(v) if isinstance(v, np.floating) else v) for k, v in row.items()}
        with self.path.open("a", encoding="utf-8") as fh:
            fh.write(json.dumps(row, sort_keys=True) + "\n")


def train(
    store,
    config: TrainConfig | str | Path | None,
    out: str | Path,
    *,
    resume: bool = False,
    epochs: int | None = None,
    device: str | None = None,
    graph: str | Path | None = None,
    progress: bool = True,
) -> Path:
    """Train a driving model from the store into the run folder ``out``.

    Parameters
    ----------
    store
        Store directory (or an open DuckDB connection with the store views).
    config
        A :class:`TrainConfig` or the path of its TOML file (``None`` with ``resume``:
        the run's own ``config.toml``).
    out
        Run folder to create (or to continue with ``resume``).
    resume
        Continue the run in ``out`` from its last checkpoint (its own config, split and
        normalisation); a missing or empty ``out`` starts a fresh run.
    epochs
        Total epochs to reach (overrides ``trainer.epochs``).
    device
        ``"cpu"``, ``"cuda"`` or ``"auto"`` (overrides ``trainer.device``).
    graph
        Road-graph folder for the route-map branch (overrides ``data.graph``).
    progress
        tqdm progress bars on stderr.

    Returns
    -------
    pathlib.Path
        The run folder.

    Raises
    ------
    ConfigError, StoreError, InputError
        Bad config, unusable store or run folder; raised before any training starts.
    """
    import torch
    from tqdm import tqdm

    from mapfeat.train.data import DriveletDataset, check_store, connect, split_drives
    from mapfeat.train.model import build_model
    from mapfeat.train.objective import Objective

    out = Path(out)
    last = latest_checkpoint(out) if out.is_dir() else None
    have_ckpt = resume and last is not None
    if last is not None and not resume:
        raise InputError(f"{out}: run folder exists and is not empty (use --resume or a new --out)")
    if not have_ckpt:  # a fresh start: refuse now, before any slow work, what is not ours
        check_output_dir(out, "train", what=_RUN_WHAT)
    cfg = None
    if config is not None:
        cfg = config if isinstance(config, TrainConfig) else load_config(config)
    elif not have_ckpt:
        cfg = _restart_config(out, resume)
    if have_ckpt:
        run_cfg = load_config(out / "config.toml")
        if cfg is not None and _comparable(cfg) != _comparable(run_cfg):
            raise ConfigError(
                f"{out}: --config differs from the run's config.toml (only epochs and device "
                "may change on --resume)"
            )
        cfg = run_cfg if cfg is None else run_cfg.replace({"trainer.epochs": cfg.trainer.epochs})
    overrides: dict[str, Any] = {}
    if epochs is not None:
        overrides["trainer.epochs"] = int(epochs)
    if device is not None:
        overrides["trainer.device"] = device
    if graph is not None:
        overrides["data.graph"] = str(Path(graph).resolve())
    if overrides:
        cfg = cfg.replace(overrides)
    t = cfg.trainer
    dev = _device(t.device)
    threads = set_threads(t.threads)

    # ---- everything that can fail on bad input happens before the run folder exists
    con = connect(store)
    store_path = _store_path(store)
    ids = check_store(con, cfg, where=str(store_path or "store"))
    renderer, gdir = _renderer(cfg, cfg.data.graph or None)
    if have_ckpt:
        split = _read_split(out / "split.json")
        norm = _read_norm(out / "norm.json")
    else:
        split = split_drives(ids, cfg.split)
        norm = None
    if not split["train"]:
        raise StoreError(f"{store_path or 'store'}: no drive left for training")
    torch.manual_seed(t.seed)
    train_ds = DriveletDataset(
        con, split["train"], cfg, norm=norm, renderer=renderer, progress=progress
    )
    norm = train_ds.norm
    if len(train_ds) == 0:
        raise StoreError(
            f"{store_path or 'store'}: no drivelet in the training drives (each needs "
            f"{cfg.data.drivelet_steps} prediction steps with {cfg.data.frames_per_step} "
            f"frames and targets {max(cfg.data.horizons)} steps ahead in one segment)"
        )
    val_ds = (
        DriveletDataset(con, split["val"], cfg, norm=norm, renderer=renderer, progress=progress)
        if split["val"]
        else None
    )

    model, disc = build_model(cfg)
    model.to(dev)
    opt_g = torch.optim.Adam(model.parameters(), lr=t.lr, weight_decay=t.weight_decay)
    opt_d = None
    if disc is not None:
        disc.to(dev)
        opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.objective.d_lr)
    objective = Objective(cfg, norm)
    start_epoch, global_step = 1, 0
    fresh = not have_ckpt
    if have_ckpt:
        epoch_done, path = latest_checkpoint(out)
        state = _load_checkpoint(path, dev)
        _load_state(model, state["model"], path, "model")
        _load_state(opt_g, state.get("opt_g"), path, "optimiser")
        if disc is not None:
            _load_state(disc, state.get("disc"), path, "discriminator")
            _load_state(opt_d, state.get("opt_d"), path, "discriminator optimiser")
        start_epoch, global_step = epoch_done + 1, int(state["global_step"])
    else:
        # marker first, then the config: a run killed before its first checkpoint can be
        # restarted (plainly, or with --resume and no --config)
        created = not out.exists()
        run_id = claim_output_dir(out, "train", entries=_RUN_ENTRIES, what=_RUN_WHAT)
        (out / "checkpoints").mkdir(exist_ok=True)

    try:
        dump_config(cfg, out / "config.toml")
        _write_json(out / "split.json", split)
        _write_json(out / "norm.json", norm)
        _write_json(
            out / "run.json",
            {
                "version": _RUN_VERSION,
                "store": store_path,
                "graph": str(gdir) if gdir else None,
                "seed": t.seed,
                "split_seed": cfg.split.seed,
                "device": str(dev),
                "torch": torch.__version__,
                "torch_threads": threads,
                "horizons_s": [h * cfg.data.step_s for h in cfg.data.horizons],
                "drivelets": {"train": len(train_ds), "val": len(val_ds) if val_ds else 0},
                "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            },
        )
        log = _Log(out / "log.jsonl")
        log.write(
            event="start", epoch=start_epoch, seed=t.seed, device=str(dev), drivelets=len(train_ds)
        )
        for epoch in range(start_epoch, t.epochs + 1):
            torch.manual_seed(t.seed * 1009 + epoch)
            gen = torch.Generator().manual_seed(t.seed * 1009 + epoch)
            loader = torch.utils.data.DataLoader(
                train_ds,
                batch_size=t.batch_size,
                shuffle=True,
                generator=gen,
                num_workers=t.num_workers,
                collate_fn=_collate,
                drop_last=len(train_ds) >= t.batch_size,
                persistent_workers=False,
            )
            n_steps = (
                len(loader)
                if not t.max_steps_per_epoch
                else min(len(loader), t.max_steps_per_epoch)
            )
            model.train()
            if disc is not None:
                disc.train()
            sums: dict[str, float] = {}
            t0 = time.perf_counter()
            seen = 0
            bar = tqdm(
                total=n_steps,
                desc=f"epoch {epoch}/{t.epochs}",
                unit="step",
                disable=not progress,
                file=sys.stderr,
            )
            for i, batch in enumerate(loader):
                if i >= n_steps:
                    break
                row = train_step(model, disc, opt_g, opt_d, objective, _to(batch, dev))
                global_step += 1
                seen += len(batch["target"])
                if not all(math.isfinite(v) for v in row.values()):
                    raise InputError(
                        f"training diverged at epoch {epoch} step {i + 1} (non-finite loss "
                        f"{row}); lower [trainer] lr or check the store's values"
                    )
                for k, v in row.items():
                    sums[k] = sums.get(k, 0.0) + v
                bar.update(1)
                bar.set_postfix(loss=f"{row['loss']:.4f}")
                if global_step % t.log_every == 0 or i + 1 == n_steps:
                    log.write(
                        event="step",
                        epoch=epoch,
                        step=i + 1,
                        global_step=global_step,
                        drivelets_per_s=seen / max(time.perf_counter() - t0, 1e-9),
                        **row,
                    )
            bar.close()
            seconds = time.perf_counter() - t0
            summary = {f"train_{k}": v / max(n_steps, 1) for k, v in sums.items()}
            if val_ds is not None and len(val_ds):
                summary.update(_validate(model, val_ds, norm, dev))
            state = {
                "epoch": epoch,
                "global_step": global_step,
                "model": model.state_dict(),
                "opt_g": opt_g.state_dict(),
            }
            if disc is not None:
                state["disc"] = disc.state_dict()
                state["opt_d"] = opt_d.state_dict()
            path = checkpoint_path(out, epoch)
            tmp = path.with_name(path.name + ".tmp")
            torch.save(state, tmp)
            tmp.replace(path)
            fresh = False
            log.write(
                event="epoch",
                epoch=epoch,
                global_step=global_step,
                seconds=seconds,
                drivelets_per_s=seen / max(seconds, 1e-9),
                checkpoint=str(path.relative_to(out)),
                **summary,
            )
    except BaseException:
        if fresh:  # only what this run wrote (its marker proves it)
            release_output_dir(out, "train", run_id, remove_dir=created)
        raise
    return out


def _restart_config(out: Path, resume: bool) -> TrainConfig:
    """The config of a run in ``out`` killed before its first checkpoint (for --resume)."""
    marker = read_marker(out) if out.is_dir() else None
    if resume and marker is not None and marker["kind"] == "train":
        if (out / "config.toml").is_file():
            print(
                f"mapfeat train: {out} has no checkpoint yet; starting it afresh with its "
                "config.toml",
                file=sys.stderr,
            )
            return load_config(out / "config.toml")
    where = f"{out} has no checkpoint and no config.toml; " if resume else ""
    raise ConfigError(f"{where}a config is needed to start a run (--config FILE)")


def _validate(model, ds, norm: dict, dev) -> dict[str, float]:
    """MAE (deg, km/h) and MSE of the validation drivelets, per horizon."""
    import torch

    model.eval()
    errs = []
    with torch.no_grad():
        for a in range(0, len(ds), 256):
            b = _to(ds.__getitems__(range(a, min(a + 256, len(ds)))), dev)
            errs.append((model(b) - b["target"]).cpu().numpy())
    model.train()
    e = np.concatenate(errs)  # [N, O, n_h, 2] normalised
    std = np.array([norm["steering_deg"]["std"], norm["speed_kmh"]["std"]])
    e = e * std
    out = {}
    for h in range(e.shape[2]):
        sfx = "" if h == 0 else f"_h{h + 1}"
        out[f"val_mae_steering_deg{sfx}"] = float(np.abs(e[:, :, h, 0]).mean())
        out[f"val_mae_speed_kmh{sfx}"] = float(np.abs(e[:, :, h, 1]).mean())
        out[f"val_mse_steering{sfx}"] = float((e[:, :, h, 0] ** 2).mean())
        out[f"val_mse_speed{sfx}"] = float((e[:, :, h, 1] ** 2).mean())
    return out


def load_run(
    run_dir: str | Path, *, epoch: int | None = None, device: str = "cpu"
) -> tuple[Any, TrainConfig, dict[str, list[str]], dict]:
    """Load a trained model from its run folder.

    Parameters
    ----------
    run_dir
        The run folder written by :func:`train`.
    epoch
        Checkpoint to load; default the last one.
    device
        Where to put the model.

    Returns
    -------
    model
        The :class:`~mapfeat.train.model.DrivingModel` in eval mode, with attributes
        ``config``, ``norm``, ``split`` and ``run_info`` (``run.json``) attached.
    config
        The run's :class:`TrainConfig`.
    split
        ``{"train", "val", "test"}`` drive ids.
    norm
        Target normalisation.
    """

    from mapfeat.train.model import DrivingModel

    run = Path(run_dir)
    if not run.is_dir():
        raise InputError(f"{run}: run folder not found")
    cfg = load_config(run / "config.toml")
    split = _read_split(run / "split.json")
    norm = _read_norm(run / "norm.json")
    info = _read_json(run / "run.json")
    if not isinstance(info, dict):
        raise CheckpointError(f"{run / 'run.json'}: not a run description (a JSON object)")
    if epoch is None:
        last = latest_checkpoint(run)
        if last is None:
            raise InputError(f"{run}: no checkpoint (training did not finish an epoch)")
        path = last[1]
    else:
        path = checkpoint_path(run, epoch)
        if not path.is_file():
            raise InputError(f"{path}: checkpoint not found")
    dev = _device(device)
    state = _load_checkpoint(path, dev)
    model = DrivingModel(cfg)
    _load_state(model, state["model"], path, "model")
    model.to(dev).eval()
    model.config, model.norm, model.split, model.run_info = cfg, norm, split, info
    return model, cfg, split, norm


def predict(
    run_or_model,
    store,
    drive_ids: Sequence[str] | None = None,
    *,
    graph: str | Path | None = None,
    batch_size: int = 512,
    device: str = "cpu",
    progress: bool = True,
):
    """Predict steering and speed for every prediction step of some drives.

    Parameters
    ----------
    run_or_model
        A run folder, or a model from :func:`load_run` (it carries config and norm).
    store
        Store directory (or DuckDB connection with the store views).
    drive_ids
        Drives to predict; default the run's test split (else val, else all drives).
    graph
        Road graph for the route-map branch; default the run's recorded graph.
    batch_size
        Steps per forward pass.
    device
        ``"cpu"``, ``"cuda"`` or ``"auto"``.
    progress
        tqdm bars on stderr.

    Returns
    -------
    pandas.DataFrame
        One row per prediction step, sorted by ``drive_id``, ``ts``: ``drive_id`` (str),
        ``ts`` (the step t whose inputs are used, ``datetime64[us, UTC]``, a ``samples``
        row), ``ts_target`` (t + 0.5 s), ``segment`` (int32), ``steering_pred``, ``speed_pred``,
        ``steering_true``, ``speed_true`` (deg, km/h, at t + 0.5 s); with a 1 s head
        also ``steering_pred_1s``, ``speed_pred_1s``, ``steering_true_1s``,
        ``speed_true_1s`` (at t + 1 s).
    """
    import pandas as pd
    import torch
    from tqdm import tqdm

    from mapfeat.train.data import DriveletDataset, check_store, connect

    if isinstance(run_or_model, str | Path):
        model, cfg, split, norm = load_run(run_or_model, device=device)
        info = model.run_info
    else:
        model = run_or_model
        cfg, norm = model.config, model.norm
        split = getattr(model, "split", None)
        info = getattr(model, "run_info", {}) or {}
    set_threads(cfg.trainer.threads)
    con = connect(store)
    all_ids = check_store(con, cfg)
    if drive_ids is None:
        if split and (split.get("test") or split.get("val")):
            drive_ids = split.get("test") or split.get("val")
        else:
            drive_ids = all_ids
    drive_ids = [str(i) for i in drive_ids]
    unknown = sorted(set(drive_ids) - set(all_ids))
    if unknown:
        raise StoreError(f"drive(s) {', '.join(unknown[:5])} have no samples in the store")
    renderer, _ = _renderer(cfg, graph or info.get("graph") or cfg.data.graph or None)
    ds = DriveletDataset(con, drive_ids, cfg, norm=norm, renderer=renderer, progress=progress)
    rows = ds.prediction_rows()
    dev = next(model.parameters()).device
    preds = []
    model.eval()
    with torch.no_grad():
        for a in tqdm(
            range(0, len(rows), batch_size),
            desc="predict",
            unit="batch",
            disable=not progress,
            file=sys.stderr,
        ):
            b = _to(ds.gather(rows[a : a + batch_size], 1), dev)
            preds.append(model(b)[:, 0].cpu().numpy())
    n_h = len(cfg.data.horizons)
    p = np.concatenate(preds) if preds else np.zeros((0, n_h, 2), np.float32)
    mean = np.array([norm["steering_deg"]["mean"], norm["speed_kmh"]["mean"]])
    std = np.array([norm["steering_deg"]["std"], norm["speed_kmh"]["std"]])
    p = p * std + mean
    tru = ds.target[rows] * std + mean
    ts = pd.to_datetime(ds.ts[rows], unit="us", utc=True).astype("datetime64[us, UTC]")
    step_us = round(cfg.data.step_s * 1e6)
    df = pd.DataFrame(
        {
            "drive_id": pd.Series(ds.drive_of(rows), dtype=object),
            "ts": ts,
            "ts_target": ts + pd.to_timedelta(cfg.data.horizons[0] * step_us, unit="us"),
            "segment": ds.segment[rows].astype(np.int32),
            "steering_pred": p[:, 0, 0],
            "speed_pred": p[:, 0, 1],
            "steering_true": tru[:, 0, 0],
            "speed_true": tru[:, 0, 1],
        }
    )
    if n_h > 1:
        sfx = f"_{cfg.data.horizons[1] * cfg.data.step_s:g}s"  # "_1s" by default
        df["steering_pred" + sfx] = p[:, 1, 0]
        df["speed_pred" + sfx] = p[:, 1, 1]
        df["steering_true" + sfx] = tru[:, 1, 0]
        df["speed_true" + sfx] = tru[:, 1, 1]
    return df.sort_values(["drive_id", "ts"], kind="stable").reset_index(drop=True)
