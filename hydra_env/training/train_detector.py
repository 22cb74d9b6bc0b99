"""Train one single-agent detector on the synthetic world (``hydra-env train``).

One readable loop: samples are generated once (every agent's scan of every ``frame_stride``-th
frame of ``train_sequences`` sequences of the training split) and held in memory; each step
draws a batch with the run's generator, augments it, and takes an AdamW step under a one-cycle
schedule. Checkpoints (safetensors: weights + optimizer moments + JSON state) make runs resumable;
``log.jsonl`` gets one line per logged step and per validation. Validation AP (the protocol of
:mod:`hydra_env.metrics`) is computed on a held-out split generated from another seed.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

from hydra_env.data.frame import FrameSource
from hydra_env.metrics import APTable
from hydra_env.perception.detector import Detector
from hydra_env.perception.grid import BEVGrid
from hydra_env.perception.head import build_targets, collate_targets, head_loss
from hydra_env.training.config import TrainConfig
from hydra_env.training.evaluate import evaluate_detector
from hydra_env.training.samples import DetectionSample, augment, collect_samples

__all__ = ["train_detector"]

def _batch(samples: list[DetectionSample], idx: np.ndarray, rng: np.random.Generator, grid: BEVGrid,
           feature_grid: BEVGrid) -> tuple[list[torch.Tensor], dict[str, torch.Tensor]]:
    aug = [augment(samples[i], rng, grid) for i in idx]
    points = [torch.from_numpy(a.points) for a in aug]
    targets = collate_targets([build_targets(a.boxes, a.labels, feature_grid) for a in aug])
    return points, targets


def _save_checkpoint(path: Path, config: TrainConfig, model: Detector, optim: torch.optim.Optimizer, sched: Any, step: int,
                     rng: np.random.Generator) -> None:
    tensors = {f"model.{k}": v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    opt_state = optim.state_dict()
    for pid, st in opt_state["state"].items():
        for k, v in st.items():
            tensors[f"optim.{pid}.{k}"] = v.detach().clone().contiguous().reshape(v.shape) if torch.is_tensor(v) \
                else torch.tensor(v)
    meta = {"config": asdict(config), "step": step, "scheduler": sched.state_dict(), "param_groups": opt_state["param_groups"],
            "rng": rng.bit_generator.state}
    tmp = path.with_suffix(".tmp")
    save_file(tensors, str(tmp), metadata={"state": json.dumps(meta, default=_json_default)})
    tmp.replace(path)


_RESUMABLE = ("log_every", "eval_every", "checkpoint_every")
"""Config fields a resumed run may change; every other field must match the checkpoint."""


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def _load_checkpoint(path: Path, config: TrainConfig, model: Detector, optim: torch.optim.Optimizer, sched: Any,
                     rng: np.random.Generator) -> int:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        meta = json.loads(f.metadata()["state"])
    saved = {k: v for k, v in meta["config"].items() if k not in _RESUMABLE}
    wanted = {k: v for k, v in json.loads(json.dumps(asdict(config))).items() if k not in _RESUMABLE}
    if saved != wanted:
        diff = {k: (saved.get(k), wanted.get(k)) for k in wanted if saved.get(k) != wanted.get(k)}
        raise ValueError(f"checkpoint {path} belongs to a run with another config (saved, requested): {diff}; "
                         "pass another --name or --no-resume")
    tensors = load_file(str(path))
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    state: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    optim.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    sched.load_state_dict(meta["scheduler"])
    rng.bit_generator.state = meta["rng"]
    return int(meta["step"])


def train_detector(config: TrainConfig, resume: bool = True, progress: bool = True,
                   train_source: FrameSource | None = None,
                   val_source: FrameSource | None = None,
                   model: Detector | None = None) -> tuple[Detector, APTable, Path]:
    """Train (or resume) a run; returns the model, its final validation table and the run folder.

    ``train_source`` / ``val_source`` replace the generated training / validation splits with any
    frame source (e.g. a recorded dataset, ``hydra_env.data.formats.open_dataset``), read in
    ``config.domain`` every ``config.frame_stride``-th frame; None keeps the generated split. A
    resumed run must be given the same sources (the checkpoint records only ``config``: put the
    dataset's root in ``config.extra`` so that another dataset is refused).

    ``model`` trains a caller's own :class:`Detector` variant (e.g. a smaller encoder, the example
    plug-in package ``examples/hydra_plugins_example``) with this loop instead of a fresh
    ``Detector.create(config.run_name, config.arch, config.domain, config.seed)``; its
    ``info.name`` must be ``config.run_name`` (a ``ValueError`` names both otherwise), and the caller
    seeds its initial weights. None (default) is that fresh detector."""
    if model is not None and model.info.name != config.run_name:
        raise ValueError(f"train_detector: the model is named {model.info.name!r} but the run is "
                         f"{config.run_name!r} (config.run_name); pass TrainConfig(name={model.info.name!r}) "
                         "or a model of that name")
    run = Path(config.out_dir) / config.run_name
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(asdict(config), indent=1))
    if model is None:
        model = Detector.create(config.run_name, config.arch, config.domain, config.seed)
    feature_grid = in_grid = model.info.feature_grid  # every grid spans the same range: crops agree
    rng = np.random.default_rng([config.seed, 77])
    optim = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(optim, max_lr=config.lr, total_steps=config.steps, pct_start=0.15)
    ckpt = run / "checkpoint.safetensors"
    step = _load_checkpoint(ckpt, config, model, optim, sched, rng) if resume and ckpt.exists() else 0

    train = collect_samples(train_source if train_source is not None else config.data_config("train"), config.domain,
                            in_grid, config.frame_stride, config.min_points, progress)
    val = collect_samples(val_source if val_source is not None else config.data_config("val"), config.domain,
                          in_grid, config.frame_stride, config.min_points, progress)
    log = (run / "log.jsonl").open("a")
    bar = tqdm(total=config.steps, initial=step, desc=config.run_name, disable=not progress)
    t0 = time.time()
    table = None
    while step < config.steps:
        model.train()
        idx = rng.choice(len(train), size=config.batch_size, replace=False)
        points, targets = _batch(train, idx, rng, in_grid, feature_grid)
        _, outputs = model(points)
        losses = head_loss(outputs, targets)
        optim.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        optim.step()
        sched.step()
        step += 1
        bar.update(1)
        if step % config.log_every == 0 or step == config.steps:
            entry = {"step": step, "lr": sched.get_last_lr()[0], "time_s": round(time.time() - t0, 1),
                     **{k: round(v.item(), 5) for k, v in losses.items()}}
            log.write(json.dumps(entry) + "\n")
            log.flush()
            bar.set_postfix(loss=f"{entry['total']:.3f}")
        if step % config.checkpoint_every == 0 or step == config.steps:
            _save_checkpoint(ckpt, config, model, optim, sched, step, rng)
        if step % config.eval_every == 0 or step == config.steps:
            table = evaluate_detector(model, val)
            log.write(json.dumps({"step": step, "val": table.as_dict()}) + "\n")
            log.flush()
    bar.close()
    if table is None:
        table = evaluate_detector(model, val)
    log.close()
    model.eval()
    return model, table, run
