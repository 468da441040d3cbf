"""Training the DeepMVS network (REFERENCE section 3): ``deepmvs train``.

Loss: cross-entropy over the D plane labels, pixels without GT ignored (label -1). Adam with
gradient-norm clipping; stage 1 trains the pretraining network, stage 2 the full network initialised
from stage 1 where parameter names (and shapes) match. Every value lives in the frozen
:class:`TrainConfig`; :data:`.train_config.TRAIN_PRESETS` holds the paper's two stages and a CPU-sized
``lite`` schedule.

Output folder ``OUT``::

    OUT/config.json                 the resolved TrainConfig (reloaded by ``--resume``)
    OUT/log.csv, OUT/log.jsonl      one row per ``log_every`` steps: loss, accuracy, grad norm, lr,
                                    timings; validation columns every ``val_every`` steps
    OUT/summary.json                last state (step, losses, best validation, files)
    OUT/checkpoints/step_N.pt       model + optimizer + step + RNG state (the last ``keep_checkpoints``)
    OUT/best.pt, OUT/final.pt       exported weights (:func:`deepmvs_cli.learning.weights.save_weights`)

Determinism: a seed fixes the initialisation and the data; batch p of the stream is a pure function of
(seed, p, worker count) (:class:`deepmvs_cli.learning.sources.TrainStream`), so a resumed run sees exactly
the batches the uninterrupted run would have seen (with the same ``num_workers``).
"""

from __future__ import annotations

import copy
import math
import random
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..core import console
from ..core.devices import resolve_device
from ..core.errors import InputError
from ..core.workspace import write_json
from .checkpoints import (
    _set_rng_state,
    checkpoint_dir,
    export_weights,
    init_from,
    list_checkpoints,
    load_checkpoint,
    save_checkpoint,
    widen_state,
)
from .sampling import SampleOptions
from .sources import make_source
from .streams import TrainStream, validation_batches
from .train_config import TrainConfig
from .train_log import TrainLog
from .validation import (
    SCALE_PROBES,
    config_holdout_batches,
    forward,
    holdout_names,
    label_loss,
    to_device,
    unseen_labels,
    validate,
    validate_refined,
)


# --------------------------------------------------------------------------------------------------
# Pieces
# --------------------------------------------------------------------------------------------------
def lr_at(config: TrainConfig, step: int) -> float:
    """Learning rate for the update that makes step ``step`` (0-based)."""
    if config.warmup_steps > 0 and step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    if config.schedule == "cosine":
        span = max(1, config.steps - config.warmup_steps)
        t = min(1.0, (step - config.warmup_steps) / span)
        lo = config.lr * config.min_lr_ratio
        return lo + 0.5 * (config.lr - lo) * (1.0 + math.cos(math.pi * t))
    return config.lr


def build_network(config: TrainConfig) -> nn.Module:
    """The network preset ``config.model`` with ``num_planes`` = ``config.num_planes``; VGG-19 ImageNet
    weights loaded for the full network when :mod:`deepmvs_cli.learning.weights` can find them."""
    from .model_config import MODEL_PRESETS
    from .network import build_model

    if config.model not in MODEL_PRESETS:
        raise InputError(f"unknown model preset {config.model!r}; choose one of: {', '.join(MODEL_PRESETS)}")
    model = build_model(config.model, num_planes=config.num_planes)
    if getattr(model.config, "backbone", "cnn") == "mobilenet_v2" and config.backbone_init != "random":
        from .weights import load_mobilenet_v2

        src = None if config.backbone_init == "imagenet" else config.backbone_init
        path = load_mobilenet_v2(model, src)  # a missing file is an error: no silent random start
        console.info(f"train: MobileNetV2 stem initialised from {path}")
    if getattr(model.config, "uses_vgg", False):
        try:
            from .weights import load_vgg19

            load_vgg19(model)
        except Exception as exc:  # noqa: BLE001 - a missing file must not stop stage-2 training silently
            console.warn(f"VGG-19 ImageNet weights not loaded ({exc}); the VGG branch sees random features")
    return model


# --------------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------------
@dataclass
class TrainResult:
    out: str
    steps: int
    resumed_from: int | None
    final_loss: float | None
    validation: dict[str, float]
    best_validation: dict[str, float] | None
    weights: str | None
    best_weights: str | None
    checkpoint: str | None
    seconds: float


def _resolve_resume(out: Path, resume: bool | str | Path) -> Path | None:
    if resume is False or resume is None:
        return None
    if resume is True:
        cks = list_checkpoints(out)
        return cks[-1] if cks else None
    p = Path(resume)
    if not p.is_file():
        raise InputError(f"--resume {p}: no such checkpoint")
    return p


def train(
    config: TrainConfig,
    out: Path,
    *,
    resume: bool | str | Path = False,
    export: Path | None = None,
    model: nn.Module | None = None,
    validation: list[dict[str, torch.Tensor]] | None = None,
) -> TrainResult:
    """Train ``config`` into the folder ``out``.

    Args:
        resume: True: continue from the latest checkpoint in ``OUT/checkpoints`` (a fresh start when there
            is none); a path: that checkpoint; False: start over (existing logs are replaced).
        export: where the final weights go (default ``OUT/final.pt``).
        model: use this network instead of ``build_network(config)`` (tests, custom architectures); it
            must follow :meth:`deepmvs_cli.learning.network.DeepMVSNet.forward`.
        validation: fixed validation batches (default: ``config.val_scenes`` synthetic scenes).

    With ``num_workers > 0`` the data comes from *spawned* loader processes (forked ones deadlock on
    locks held by open3d's and torch's threads), so a script calling this needs the usual
    ``if __name__ == "__main__":`` guard; the CLI has it.
    """
    run = _Run.start(config, Path(out), resume, model, validation)
    try:
        run.loop()
    except KeyboardInterrupt:
        if run.step > 0 and not run.checkpointed_now():
            run.checkpoint()
            console.info(f"train: interrupted; checkpoint {run.last_ckpt} (rerun with --resume)")
        run.log.close()
        raise
    return run.finish(export)


class _Run:
    """One training run: set-up (:meth:`start`), steps (:meth:`step_once`), validation, checkpoints,
    and the final export (:meth:`finish`)."""

    def __init__(self, config: TrainConfig, out: Path) -> None:
        self.config, self.out = config, out
        self.t_start = time.perf_counter()
        self.step = 0
        self.extra: dict[str, Any] = {}
        self.ck: dict[str, Any] | None = None
        self.last_ckpt: Path | None = None
        self.final_loss: float | None = None
        self.best_path = out / "best.pt"
        self.classical_score: dict[str, float] | None = None
        self.classical_wide: dict[str, float] | None = None
        self.holdout_wide: list[dict[str, Any]] = []
        self.window: dict[str, list[float]] = {
            k: [] for k in ("loss", "acc", "within2", "grad_norm", "data_s", "step_s", "unseen", "corr_ms")
        }

    # -- set-up ------------------------------------------------------------------------------------
    @classmethod
    def start(
        cls,
        config: TrainConfig,
        out: Path,
        resume: bool | str | Path,
        model: nn.Module | None,
        validation: list[dict[str, torch.Tensor]] | None,
    ) -> _Run:
        """Validate the settings, build (or resume) the model and optimizer, the validation sets and the
        log."""
        config.validate()
        out.mkdir(parents=True, exist_ok=True)
        run = cls(config, out)
        ck_path = _resolve_resume(out, resume)
        run.ck = load_checkpoint(ck_path) if ck_path is not None else None
        run.last_ckpt = ck_path
        if resume is True and run.ck is None:
            console.info(f"train: no checkpoint in {checkpoint_dir(out)}; starting from step 0")
        if run.ck is not None:
            _warn_config_changes(TrainConfig.from_dict(run.ck["config"]), config)
        random.seed(config.seed)
        np.random.seed(config.seed % 2**32)
        torch.manual_seed(config.seed)
        run.device = resolve_device(config.device)
        run._build_model(model)
        if run.ck is not None:
            run._restore(ck_path)
        write_json(out / "config.json", config.to_dict())
        run.sample_opt, run.synth_opt = config.sample_options(), config.synth_options()
        if validation is None and config.val_scenes > 0 and config.val_every > 0:
            console.info(f"train: building {config.val_scenes} fixed synthetic validation samples")
            validation = validation_batches(
                run.sample_opt, run.synth_opt, config.val_scenes, config.val_patch
            )
        run.validation = validation or []
        run.holdout = config_holdout_batches(config, run.sample_opt) if config.holdout else []
        if config.holdout and config.holdout_wide and config.model == "residual":
            run.holdout_wide = config_holdout_batches(config, run.sample_opt, wide=True)
        run.log = TrainLog(out, run.step if run.ck is not None else None)
        run.best = run.extra.get("best_validation")
        if run.ck is not None and run.best is not None and _validation_changed(run.ck["config"], config):
            console.info(
                "train: the validation samples changed since the checkpoint; best.pt is chosen afresh"
            )
            run.best = None
        run.last_val = run.extra.get("last_validation") or {}
        return run

    def _build_model(self, model: nn.Module | None) -> None:
        config = self.config
        self.model = model if model is not None else build_network(config)
        self.model.to(self.device)
        self.model.train()
        if config.init and self.ck is None:
            loaded, left = init_from(self.model, Path(config.init))
            console.info(
                f"train: initialised {len(loaded)} tensors from {config.init}; "
                f"{len(left)} left as initialised"
            )
        if config.freeze:
            frozen = [n for n, _ in self.model.named_parameters() if n.startswith(tuple(config.freeze))]
            if not frozen:
                raise InputError(
                    f"freeze {list(config.freeze)}: no parameter name starts with these prefixes"
                )
            for n, p in self.model.named_parameters():
                if n in frozen:
                    p.requires_grad_(False)
            console.info(f"train: {len(frozen)} parameter tensors frozen ({', '.join(config.freeze)})")
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        # the averaged weights (config.ema_decay > 0): what validation scores and the exports carry
        self.ema: nn.Module | None = None
        if config.ema_decay > 0:
            self.ema = copy.deepcopy(self.model).eval()
            self.ema.requires_grad_(False)
            # (averaged, live) tensor pairs, built once: state_dict tensors share the modules' storage
            # and load_state_dict copies into them, so the pairs stay valid for the whole run
            params = {n for n, _ in self.model.named_parameters()}
            live, avg = self.model.state_dict(), self.ema.state_dict()
            pairs = [(avg[k], live[k], k in params and live[k].is_floating_point()) for k in avg]
            self._ema_avg = [(a, v) for a, v, p in pairs if p]
            self._ema_copy = [(a, v) for a, v, p in pairs if not p]  # buffers: copied as they are
        opt_cls = torch.optim.AdamW if config.optimizer == "adamw" else torch.optim.Adam
        self.opt = opt_cls(
            self.params, lr=config.lr, betas=tuple(config.betas), weight_decay=config.weight_decay
        )

    def _restore(self, ck_path: Path | None) -> None:
        ck = self.ck
        assert ck is not None
        state = dict(ck["model"])
        widened = widen_state(self.model.state_dict(), state)
        self.model.load_state_dict(state)
        cfg = getattr(self.model, "config", None)
        new_net = cfg.to_dict() if cfg is not None else {}
        # the checkpoint's settings with the defaults of those added since (e.g. res_visibility)
        old_net = (
            type(cfg).from_dict(ck["model_config"]).to_dict()
            if cfg is not None and ck.get("model_config")
            else {}
        )
        net_changed = sorted(k for k in old_net if old_net[k] != new_net.get(k))
        if net_changed:  # same parameter shapes (load_state_dict checked them), another network setting
            console.warn(
                "resuming with other network settings: "
                + ", ".join(f"{k} {old_net[k]} -> {new_net[k]}" for k in net_changed)
            )
        if self.ema is not None:
            # a checkpoint of a run without the average starts it at the checkpoint's weights
            ema = dict(ck["ema"] if isinstance(ck.get("ema"), dict) else ck["model"])
            widen_state(self.ema.state_dict(), ema)
            self.ema.load_state_dict(ema)
        opt_state = ck["optimizer"]
        if widened:  # the widened tensors' Adam moments start afresh (with their own step count)
            names = [n for n, p in self.model.named_parameters() if p.requires_grad]
            drop = {i for i, n in enumerate(names) if n in widened}
            opt_state = {**opt_state, "state": {i: v for i, v in opt_state["state"].items() if i not in drop}}
            groups = opt_state["param_groups"]
            added = len(names) - sum(len(g["params"]) for g in groups)
            if added > 0 and len(groups) == 1:  # parameters registered after the old ones: appended
                g = dict(groups[0])
                g["params"] = [*g["params"], *range(max(g["params"], default=-1) + 1, len(names))]
                opt_state = {**opt_state, "param_groups": [g]}
            console.warn(
                f"train: {', '.join(widened)} widened for the new inputs (zeros: the network is unchanged "
                "at this step; their optimizer moments start afresh)"
            )
        self.opt.load_state_dict(opt_state)
        _set_rng_state(ck["rng"])
        self.step = int(ck["step"])
        self.extra = dict(ck.get("extra") or {})
        if self.extra.get("num_workers") not in (None, self.config.num_workers):
            console.warn(
                f"resuming with num_workers={self.config.num_workers} "
                f"(checkpoint: {self.extra['num_workers']}): "
                "the data stream continues, but not batch-for-batch as the original run"
            )
        console.info(f"train: resumed from {ck_path} at step {self.step}")

    def _loader(self) -> torch.utils.data.DataLoader:
        config = self.config
        excl = holdout_names(config)
        sources = [
            make_source(s, self.sample_opt, self.synth_opt, config.seed, exclude=excl) for s in config.data
        ]
        stream = TrainStream(
            sources,
            self.sample_opt,
            config.batch_size,
            config.seed,
            start=self.step,
            reuse=config.synth_reuse,
            weights=config.data_weights,
        )
        return torch.utils.data.DataLoader(
            stream,
            batch_size=None,
            num_workers=config.num_workers,
            pin_memory=self.device.type == "cuda",
            prefetch_factor=2 if config.num_workers > 0 else None,
            persistent_workers=False,
            # forked workers deadlock on locks held by open3d's / torch's threads in the parent
            multiprocessing_context="spawn" if config.num_workers > 0 else None,
        )

    # -- the loop ----------------------------------------------------------------------------------
    def loop(self) -> None:
        config = self.config
        if self.step >= config.steps:
            return
        it = iter(self._loader())
        with console.progress() as prog:
            task = prog.add_task("train", total=config.steps, completed=self.step)
            t_prev = time.perf_counter()
            while self.step < config.steps:
                t0 = time.perf_counter()
                batch = to_device(next(it), self.device)
                t1 = time.perf_counter()
                if not self.step_once(batch):
                    continue
                now = time.perf_counter()
                self.window["data_s"].append(t1 - t0)
                self.window["step_s"].append(now - t_prev)
                t_prev = now
                prog.update(task, advance=1, description=f"train loss {self.final_loss:.3f}")
                if self.step % config.log_every == 0 or self.step == config.steps:
                    self._log_window(now)
                if config.val_every > 0 and self.step % config.val_every == 0:
                    self.run_validation()
                if config.checkpoint_every > 0 and self.step % config.checkpoint_every == 0:
                    self.checkpoint()

    def step_once(self, batch: dict[str, torch.Tensor]) -> bool:
        """One optimisation step on ``batch``; False when the loss was not finite (update skipped)."""
        config = self.config
        self.lr = lr_at(config, self.step)
        for g in self.opt.param_groups:
            g["lr"] = self.lr
        use_amp = config.amp and self.device.type == "cuda"
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=use_amp):
            logits = forward(self.model, batch, crop=config.crop_neighbors)
        weight = None
        if config.unseen_weight != 1.0:  # the pixels whose answer no neighbour sees count more (or less)
            unseen = unseen_labels(batch["label"], batch["homographies"], tuple(batch["nbrs"].shape[-2:]))
            weight = 1.0 + (config.unseen_weight - 1.0) * unseen.float()
            labelled = int((batch["label"] >= 0).sum())
            self.window["unseen"].append(float(unseen.sum()) / max(labelled, 1))  # log.jsonl only
        loss = label_loss(logits, batch["label"], weight)
        corr = getattr(self.model, "last_correction", None)
        if corr is not None:  # the residual network's pooled correction of this forward pass
            self.model.last_correction = None  # no graph kept past the step (nor in an EMA deepcopy)
            corr_ms = corr.float().square().mean()
            self.window["corr_ms"].append(float(corr_ms.detach()))  # log.jsonl only
            if config.correction_l2 > 0.0:
                loss = loss + config.correction_l2 * corr_ms
        if not torch.isfinite(loss):
            console.warn(f"train: non-finite loss at step {self.step}; update skipped")
            self.step += 1
            return False
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        max_norm = config.grad_clip if config.grad_clip > 0 else float("inf")
        gn = float(torch.nn.utils.clip_grad_norm_(self.params, max_norm))
        self.opt.step()
        if self.ema is not None:
            self._update_ema()
        self.step += 1
        with torch.no_grad():
            pred = logits.argmax(1)
            lab = batch["label"]
            ok = lab >= 0
            self.window["acc"].append(float((pred == lab)[ok].float().mean()))
            self.window["within2"].append(float(((pred - lab).abs() <= 2)[ok].float().mean()))
        self.final_loss = loss.item()
        self.window["loss"].append(self.final_loss)
        self.window["grad_norm"].append(gn)
        return True

    @torch.no_grad()
    def _update_ema(self) -> None:
        """ema <- d * ema + (1 - d) * weights, with the usual warm-up of d over the first steps;
        buffers (e.g. BatchNorm statistics) are copied."""
        d = min(self.config.ema_decay, (1 + self.step) / (10 + self.step))
        for a, v in self._ema_avg:
            a.mul_(d).add_(v, alpha=1 - d)
        for a, v in self._ema_copy:
            a.copy_(v)

    @property
    def scored(self) -> nn.Module:
        """The weights validation scores and the exports carry: the average when there is one."""
        return self.ema if self.ema is not None else self.model

    def _log_window(self, now: float) -> None:
        config = self.config
        row = {k: float(np.mean(v)) for k, v in self.window.items() if v}
        row.update(
            step=self.step,
            time_s=round(now - self.t_start, 2),
            lr=self.lr,
            samples_per_s=config.batch_size / max(row.get("step_s", 1e-9), 1e-9),
        )
        self.log.write(row)
        if not console.console.is_terminal and self.step % (5 * config.log_every) == 0:
            console.info(
                f"train: step {self.step}/{config.steps} loss {row['loss']:.4f} acc {row['acc']:.3f} "
                f"lr {self.lr:.2e} {row['step_s']:.2f} s/step (data {row['data_s']:.2f} s)"
            )
        self.window = {k: [] for k in self.window}

    # -- validation and checkpoints ----------------------------------------------------------------
    def run_validation(self) -> None:
        """Score the fixed validation batches (and the held-out sequence); export ``best.pt`` when the
        deciding score improved (held-out abs_rel when there is real held-out data)."""
        if not self.validation and not self.holdout:
            return
        config = self.config
        last_val = validate(self.scored, self.validation, self.device)
        if self.holdout:
            hv = validate(self.scored, self.holdout, self.device)
            last_val.update({f"hold_{k[4:]}": v for k, v in hv.items() if k[4:] in ("geo", "abs_rel", "a1")})
            if getattr(self.model, "config", None) is not None and self.model.config.arch == "residual":
                if self.classical_score is None:  # fixed samples: the classical score never changes
                    self.classical_score = validate_refined(self.scored, self.holdout, self.device, True)
                # scored as the weights are used, plus the scale probes (a logged diagnostic)
                rv = validate_refined(self.scored, self.holdout, self.device, scales=SCALE_PROBES)
                last_val.update({f"hold_crf_{k}": v for k, v in rv.items()})
                last_val.update({f"hold_classical_{k}": v for k, v in self.classical_score.items()})
                if self.holdout_wide:
                    if self.classical_wide is None:
                        self.classical_wide = validate_refined(
                            self.scored, self.holdout_wide, self.device, True
                        )
                    ww = validate_refined(self.scored, self.holdout_wide, self.device)
                    last_val.update({f"hold_wide_crf_{k}": v for k, v in ww.items()})
                    last_val.update({f"hold_wide_classical_{k}": v for k, v in self.classical_wide.items()})
        self.last_val = last_val
        self.log.write(
            {"step": self.step, "time_s": round(time.perf_counter() - self.t_start, 2), **last_val}
        )
        key = "val_abs_rel" if math.isfinite(last_val.get("val_abs_rel", float("nan"))) else "val_loss"
        if math.isfinite(last_val.get("hold_abs_rel", float("nan"))):
            key = "hold_abs_rel"  # real held-out data decides the best weights when there is some
        if math.isfinite(last_val.get("hold_crf_abs_rel", float("nan"))):
            key = "hold_crf_abs_rel"  # a residual model: the product's score after the CRF decides
        if self.best is None or last_val[key] < self.best.get(key, float("inf")):
            self.best = {**last_val, "step": self.step}
            export_weights(
                self.scored,
                self.best_path,
                {"train_config": config.to_dict(), "step": self.step, "validation": last_val},
            )
        console.info(
            f"train: step {self.step} validation loss {last_val['val_loss']:.4f} "
            f"acc {last_val['val_acc']:.3f} "
            f"geo {last_val['val_geo']:.4f} abs_rel {last_val['val_abs_rel']:.4f}"
            + (f"; held-out {config.holdout} abs_rel {last_val['hold_abs_rel']:.4f}" if self.holdout else "")
            + (
                f"; after the CRF {last_val['hold_crf_abs_rel']:.4f} (classical "
                f"{last_val['hold_classical_abs_rel']:.4f}), a1 {last_val['hold_crf_a1']:.3f} "
                f"(classical {last_val['hold_classical_a1']:.3f}), at infinity "
                f"{last_val.get('hold_crf_far', float('nan')):.3f} "
                f"(classical {last_val.get('hold_classical_far', float('nan')):.3f}), off by > 50 % "
                f"{last_val.get('hold_crf_gross', float('nan')):.3f} "
                f"(classical {last_val.get('hold_classical_gross', float('nan')):.3f}), among the "
                f"{last_val.get('hold_crf_unseen', float('nan')):.3f} no neighbour sees "
                f"{last_val.get('hold_crf_gross_unseen', float('nan')):.3f} "
                f"(classical {last_val.get('hold_classical_gross_unseen', float('nan')):.3f}); on the "
                f"{last_val.get('hold_crf_dark', float('nan')):.3f} dark pixels abs_rel "
                f"{last_val.get('hold_crf_dark_abs_rel', float('nan')):.4f} "
                f"(classical {last_val.get('hold_classical_dark_abs_rel', float('nan')):.4f})"
                + (
                    f"; wide neighbours {last_val['hold_wide_crf_abs_rel']:.4f} "
                    f"(classical {last_val['hold_wide_classical_abs_rel']:.4f})"
                    if "hold_wide_crf_abs_rel" in last_val
                    else ""
                )
                if "hold_crf_abs_rel" in last_val
                else ""
            )
        )

    def checkpointed_now(self) -> bool:
        return self.last_ckpt is not None and self.last_ckpt.name.endswith(f"{self.step:08d}.pt")

    def checkpoint(self) -> None:
        config = self.config
        self.last_ckpt = save_checkpoint(
            self.out,
            self.model,
            self.opt,
            self.step,
            config,
            {
                "num_workers": config.num_workers,
                "best_validation": self.best,
                "last_validation": self.last_val,
                "elapsed_s": self.extra.get("elapsed_s", 0.0) + time.perf_counter() - self.t_start,
            },
            ema=self.ema,
        )
        write_json(
            self.out / "summary.json",
            {
                "step": self.step,
                "steps": config.steps,
                "checkpoint": str(self.last_ckpt),
                "validation": self.last_val,
                "best": self.best,
            },
        )

    def finish(self, export: Path | None) -> TrainResult:
        """Last validation and checkpoint, the final weights, ``OUT/summary.json``."""
        config = self.config
        if (self.validation or self.holdout) and (
            config.val_every <= 0 or self.step % config.val_every != 0 or not self.last_val
        ):
            self.run_validation()
        if not self.checkpointed_now():
            self.checkpoint()
        self.log.close()
        weights = export_weights(
            self.scored,
            Path(export) if export else self.out / "final.pt",
            {"train_config": config.to_dict(), "step": self.step, "validation": self.last_val},
        )
        res = TrainResult(
            out=str(self.out),
            steps=self.step,
            resumed_from=int(self.ck["step"]) if self.ck is not None else None,
            final_loss=self.final_loss,
            validation=self.last_val,
            best_validation=self.best,
            weights=str(weights),
            best_weights=str(self.best_path) if self.best_path.exists() else None,
            checkpoint=str(self.last_ckpt) if self.last_ckpt else None,
            seconds=time.perf_counter() - self.t_start,
        )
        write_json(self.out / "summary.json", asdict(res))
        return res


_DATA_FIELDS = {f.name for f in fields(SampleOptions)} | {"seed", "batch_size", "data", "synth_reuse"}


_VALIDATION_FIELDS = ("holdout", "holdout_samples", "holdout_patch", "val_patch", "val_scenes", "seed")


def _validation_changed(old: dict[str, Any], new: TrainConfig) -> bool:
    """Whether the fixed validation samples differ from those the checkpoint's best was scored on."""
    a, b = TrainConfig.from_dict(old).to_dict(), new.to_dict()
    return any(a.get(k) != b.get(k) for k in _VALIDATION_FIELDS)


def _warn_config_changes(old: TrainConfig, new: TrainConfig) -> None:
    a, b = old.to_dict(), new.to_dict()
    changed = sorted(k for k in a if a[k] != b.get(k))
    if changed:
        console.info(f"train: settings changed since the checkpoint: {', '.join(changed)}")
    data_changed = [k for k in changed if k in _DATA_FIELDS or k.startswith("synth_")]
    if data_changed:
        console.warn(
            f"resuming with different data settings ({', '.join(data_changed)}): not a replay of the run"
        )
