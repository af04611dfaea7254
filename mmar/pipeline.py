"""The whole pipeline for one resolved config: prepare -> trained stages -> evaluation -> record.

Each model family (MotionMAR, SAGE) declares its stages — their order, what each is trained
from and how its data is fed — and how its trained stages become a predictor for the evaluation
protocol. Every stage goes through the content-addressed cache (:mod:`mmar.stage_cache`): trained
once, reused by every later job whose config leads to the same stage.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import get_class
from omegaconf import DictConfig, OmegaConf

from mmar.data.datamodule import MotionDataModule
from mmar.data.prepare import prepare
from mmar.data.store import MotionStore
from mmar.paths import RESULTS_DIR
from mmar.paths import cache_dir as default_cache_dir
from mmar.stage_cache import StageEntry, locked, stage_entry
from mmar.training import fit_stage, make_trainer, stage_precision
from mmar.utils import plain, stable_hash

log = logging.getLogger(__name__)
WEIGHTS = ("trained", "official")  # conf/weights

# What Lightning says about every fit that is expected here: the frozen upstream models are in eval
# mode on purpose, the store is memory-mapped (loader workers are optional), tiny runs log rarely.
for message in (
    ".*module\\(s\\) in eval mode.*", ".*does not have many workers.*",
    ".*smaller than the logging interval.*", ".*isinstance\\(treespec, LeafSpec\\).*",
):  # fmt: skip
    warnings.filterwarnings("ignore", message=message)


def window_datamodule(
    module, store: MotionStore, cfg: DictConfig, fit: Mapping
) -> MotionDataModule:
    """Random training windows, whole validation sequences (tokenizer and generator)."""
    data = cfg.data
    return MotionDataModule(
        store, window=data.window, windows_per_sequence=fit["windows_per_sequence"],
        batch_size=fit["batch_size"], num_workers=data.num_workers, pin_memory=data.pin_memory,
        val_fraction=data.val_fraction, val_on_test=data.val_on_test,
        max_val_sequences=fit.get("val_sequences"),
    )  # fmt: skip


def module_datamodule(module, store: MotionStore, cfg: DictConfig, fit: Mapping):
    """Stages that feed themselves (the refiner trains on its own generated inputs)."""
    data = cfg.data
    return module.datamodule(
        store, batch_size=fit["batch_size"], val_fraction=data.val_fraction,
        val_on_test=data.val_on_test, num_workers=data.num_workers,
        max_val_sequences=fit.get("val_sequences"),
    )  # fmt: skip


@dataclass(frozen=True)
class StageSpec:
    upstream: tuple[str, ...] = ()
    datamodule: Callable = window_datamodule
    cache_dir: bool = False  # the stage keeps files of its own (generated inputs) in its entry


@dataclass(frozen=True)
class Family:
    stages: dict[str, StageSpec]
    predictor: Callable[[Mapping[str, StageEntry], DictConfig], tuple[Any, Any]]
    counted: tuple[str, ...] = field(default=())  # stages whose parameters the paper reports


def motionmar_predictor(entries: Mapping[str, StageEntry], cfg: DictConfig):
    from mmar.stages.generator import load_predictor

    predictor = load_predictor(
        entries["tokenizer"].model_file, entries["generator"].model_file, plain(cfg.generator.decoding),
        seed=cfg.seed,
    )  # fmt: skip
    return predictor, trained_refiner(entries, "refiner")


def trained_refiner(entries: Mapping[str, StageEntry], stage: str):
    """The frozen GRU refiner of ``stage``, or None where the job has no such stage (no_mrn)."""
    if stage not in entries:
        return None
    from mmar.stages.refiner import load_refiner

    return load_refiner(entries[stage].model_file)


def sage_predictor(entries: Mapping[str, StageEntry], cfg: DictConfig):
    from mmar.stages.sage import load_sage_predictor

    predictor = load_sage_predictor(
        entries["sage_upper"].model_file, entries["sage_lower"].model_file,
        entries["sage_decoder"].model_file, cfg.sage_decoder.sample_steps, seed=cfg.seed,
        noise=cfg.sage_refiner.noise,
    )  # fmt: skip
    return predictor, trained_refiner(entries, "sage_refiner")


FAMILIES: dict[str, Family] = {
    "motionmar": Family(
        stages={
            "tokenizer": StageSpec(),
            "generator": StageSpec(upstream=("tokenizer",)),
            "refiner": StageSpec(
                upstream=("tokenizer", "generator"), datamodule=module_datamodule, cache_dir=True
            ),
        },
        predictor=motionmar_predictor,
        counted=(
            "generator",
            "refiner",
        ),  # the paper's 42.36 M: MAN with SAC + MRN, tokenizer not counted
    ),
    "sage": Family(
        stages={
            "sage_vqvae": StageSpec(),
            "sage_upper": StageSpec(upstream=("sage_vqvae",)),
            "sage_lower": StageSpec(upstream=("sage_vqvae", "sage_upper")),
            "sage_decoder": StageSpec(upstream=("sage_vqvae", "sage_upper", "sage_lower")),
            "sage_refiner": StageSpec(
                ("sage_upper", "sage_lower", "sage_decoder"), module_datamodule, cache_dir=True
            ),
        },
        predictor=sage_predictor,
        # the published preset has 136.47 M parameters over all five (the paper lists 137.35 M)
        counted=("sage_vqvae", "sage_upper", "sage_lower", "sage_decoder", "sage_refiner"),
    ),
}


def data_fingerprint(store: MotionStore, data: DictConfig) -> str:
    """What a trained stage depends on in the data: the sources' bytes, the features and the split."""
    m = store.manifest
    return stable_hash({
        "sources": {name: s["sha256"] for name, s in m["sources"].items()},
        "tracked": m["tracked_joints"], "skeleton": m["skeleton"]["rest_joints"],
        "features": m["feature_version"], "window": data.window,
        "validation": [data.val_fraction, data.val_on_test],
    })  # fmt: skip


def data_info(store: MotionStore, data: DictConfig) -> dict:
    """What every stage is told about the data."""
    return {
        "tracked_joints": list(store.tracked_joints), "rest_joints": store.manifest["skeleton"]["rest_joints"],
        "fps": int(data.fps), "window": int(data.window),
    }  # fmt: skip


@dataclass
class StageRun:
    entry: StageEntry
    cached: bool
    seconds: float
    parameters: int


def trainable_parameters(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def stage_config(name: str, cfg: DictConfig) -> tuple[dict, dict, dict]:
    """A stage's resolved section (without ``fit``), its ``fit`` and what its cache key hashes."""
    section = OmegaConf.to_container(cfg[name], resolve=True)
    fit = section.pop("fit")
    precision = stage_precision(cfg.trainer, fit)
    return section, fit, {"stage": section, "fit": fit, "seed": cfg.seed, "precision": precision}


def find_entry(
    name: str, spec: StageSpec, cfg: DictConfig, store: MotionStore, upstream: Mapping
) -> StageEntry:
    """The cache entry of stage ``name`` trained from the ``upstream`` entries (done or not)."""
    hashed = stage_config(name, cfg)[2]
    keys = {u: upstream[u].key for u in spec.upstream}
    return stage_entry(_cache(cfg), name, hashed, data_fingerprint(store, cfg.data), keys)


def run_stage(
    name: str, spec: StageSpec, cfg: DictConfig, store: MotionStore, runs: dict, loggers
) -> StageRun:
    """Train one stage unless its cache entry is already done; return the entry and what it cost."""
    section, fit, _ = stage_config(name, cfg)
    entry = find_entry(name, spec, cfg, store, {u: runs[u].entry for u in spec.upstream})
    with locked(entry):
        if entry.done:
            log.info("stage %s: reusing %s", name, entry.path)
            return StageRun(
                entry, cached=True, seconds=0.0, parameters=entry.info.get("parameters", 0)
            )
        started = time.perf_counter()
        L.seed_everything(cfg.seed, workers=True)
        kwargs = {"data": data_info(store, cfg.data)}
        kwargs.update({f"{u}_path": str(runs[u].entry.model_file) for u in spec.upstream})
        if spec.cache_dir:
            kwargs["cache_dir"] = str(entry.path / "inputs")
        target = get_class(section.pop("_target_"))
        module = target(**section, **kwargs)
        datamodule = spec.datamodule(module, store, cfg, fit)
        trainer = make_trainer(
            entry, plain(cfg.trainer), fit, loggers(name), progress=cfg.get("progress", True)
        )
        fit_stage(module, datamodule, entry, trainer)
        seconds = time.perf_counter() - started
        parameters = trainable_parameters(module)
        entry.save(
            module.export(), {"parameters": parameters, "seconds": seconds, "epochs": fit["epochs"]}
        )
    return StageRun(entry, cached=False, seconds=seconds, parameters=parameters)


def trained_stages(cfg: DictConfig, store: MotionStore) -> dict[str, StageRun]:
    """The config's stages without training any: imported (``weights=official``) or cached."""
    if cfg.weights.source == "official":
        from mmar.official import official_entries

        entries = official_entries(cfg, _cache(cfg))
    else:
        family, entries = FAMILIES[cfg.family], {}
        for name in cfg.stages:
            entries[name] = find_entry(name, family.stages[name], cfg, store, entries)
            if not entries[name].done:
                raise ValueError(
                    f"stage {name} of this config is not trained ({entries[name].path}); "
                    "train it with python train.py and the same overrides"
                )
    return {
        n: StageRun(e, cached=True, seconds=0.0, parameters=e.info.get("parameters", 0))
        for n, e in entries.items()
    }


def trained_predictor(cfg: DictConfig, store: MotionStore):
    """The family's predictor and refiner from the config's trained (or imported) stages."""
    check_config(cfg)
    runs = trained_stages(cfg, store)
    return evaluated_models(cfg, runs)


def evaluated_models(cfg: DictConfig, runs: Mapping[str, StageRun]):
    """The family's predictor and refiner of ``runs``, on the evaluation device."""
    predictor, refiner = FAMILIES[cfg.family].predictor({n: r.entry for n, r in runs.items()}, cfg)
    device = eval_device(cfg)
    return predictor.to(device), None if refiner is None else refiner.to(device)


def eval_device(cfg: DictConfig) -> torch.device:
    """``eval.device``; ``auto``: the GPU when the trainer uses one (and CUDA is there), else CPU."""
    wanted = cfg.eval.get("device") or "auto"
    if wanted == "auto":
        gpu = cfg.trainer.accelerator == "gpu" and torch.cuda.is_available()
        wanted = "cuda" if gpu else "cpu"
    return torch.device(wanted)


def check_config(cfg: DictConfig) -> None:
    if cfg.family not in FAMILIES:
        raise ValueError(f"family={cfg.family!r} unknown; known: {', '.join(FAMILIES)}")
    family = FAMILIES[cfg.family]
    unknown = [s for s in cfg.stages if s not in family.stages]
    if unknown:
        raise ValueError(
            f"stages {unknown} are not stages of this model (has {list(family.stages)})"
        )
    if cfg.weights.source not in WEIGHTS:
        raise ValueError(f"weights.source must be one of {WEIGHTS}, got {cfg.weights.source!r}")
    if cfg.weights.source == "official" and cfg.family != "motionmar":
        raise ValueError(f"weights=official: the release is MotionMAR's, not {cfg.family}'s")


def _cache(cfg: DictConfig) -> Path:
    return (
        Path(cfg.paths.cache_dir).expanduser().resolve()
        if cfg.paths.cache_dir
        else default_cache_dir()
    )


def results_dir(cfg: DictConfig) -> Path:
    return Path(cfg.paths.results_dir).expanduser() if cfg.paths.get("results_dir") else RESULTS_DIR


class Loggers:
    """Per-stage loggers of one job: CSV/TensorBoard folders per stage, one W&B run for the job."""

    def __init__(self, cfg: DictConfig, output_dir: Path):
        self.cfg, self.output_dir, self.wandb_run = cfg, output_dir, None

    def __call__(self, stage: str) -> list:
        from hydra.utils import instantiate

        loggers = []
        for name, spec in (self.cfg.get("logger") or {}).items():
            if name == "wandb":
                loggers.append(instantiate(spec, experiment=self.wandb(), prefix=stage))
            else:
                loggers.append(instantiate(spec, save_dir=str(self.output_dir), name=stage))
        return loggers

    def wandb(self):
        """The job's W&B run, created on first use; offline unless the user set WANDB_MODE."""
        if self.wandb_run is None:
            import os

            import wandb

            os.environ.setdefault("WANDB_MODE", "offline")
            spec = self.cfg.logger.wandb
            self.wandb_run = wandb.init(
                project=spec.get("project", "mmar"), group=spec.get("group"), dir=str(self.output_dir),
                name=run_label(self.cfg), config=OmegaConf.to_container(self.cfg, resolve=True),
                reinit="finish_previous",
            )  # fmt: skip
        return self.wandb_run

    def final(self, record: dict) -> None:
        """The test metrics as a W&B summary and table, then close the run."""
        if self.wandb_run is None and "wandb" in (self.cfg.get("logger") or {}):
            self.wandb()
        if self.wandb_run is not None:
            import wandb

            self.wandb_run.summary.update({f"test/{k}": v for k, v in record["metrics"].items()})
            rows = record.get("per_sequence") or []
            if rows:
                columns = list(rows[0])
                table = wandb.Table(columns=columns, data=[[r[c] for c in columns] for r in rows])
                self.wandb_run.log({"test/per_sequence": table})
            self.close(0 if record.get("status") == "ok" else 1)

    def close(self, exit_code: int = 0) -> None:
        if self.wandb_run is not None:
            self.wandb_run.finish(exit_code=exit_code)
            self.wandb_run = None


def run_label(cfg: DictConfig) -> str:
    meta = cfg.meta
    return "-".join(
        str(x) for x in (cfg.data.name, meta.model, meta.ablation, f"seed{cfg.seed}") if x
    )


def output_dir(cfg: DictConfig) -> Path:
    """The job's log folder: Hydra's per-job output folder, or ``paths.output_dir`` when set."""
    try:
        return Path(cfg.paths.output_dir)
    except Exception:  # composed outside a Hydra job: the hydra: resolver has nothing to read
        return _cache(cfg) / "outputs" / run_label(cfg)


def run(cfg: DictConfig, loggers: Loggers | None = None) -> dict:
    """Prepare, train every stage of ``cfg.stages`` (or reuse it), evaluate, write the record."""
    from mmar.eval.evaluate import Evaluator
    from mmar.results import new_record, write_record

    started = time.perf_counter()
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.seed"):
        logging.getLogger(name).setLevel(logging.WARNING)  # per-fit chatter; errors still show
    loggers = loggers or Loggers(cfg, output_dir(cfg))
    check_config(cfg)
    family = FAMILIES[cfg.family]

    timings = {}
    store = prepare(cfg.data, _cache(cfg), cfg.prepare.workers, progress=cfg.get("progress", True))
    timings["prepare"] = time.perf_counter() - started
    runs: dict[str, StageRun] = {}
    if cfg.weights.source == "official":  # imported: nothing to train
        runs = trained_stages(cfg, store)
    for name in cfg.stages:
        if name not in runs:
            runs[name] = run_stage(name, family.stages[name], cfg, store, runs, loggers)
        timings[name] = runs[name].seconds

    predictor, refiner = evaluated_models(cfg, runs)
    evaluator = Evaluator(
        predictor, refiner, protocol=cfg.eval.protocol, window=cfg.data.window,
        batch_windows=cfg.eval.batch_windows, fps=cfg.data.fps, gt_rotations=cfg.eval.gt_rotations,
    )  # fmt: skip
    result = evaluator.evaluate(
        store.split("test"), cfg.eval.max_sequences, progress=cfg.get("progress", True)
    )
    timings["evaluate"] = result.seconds
    timings["total"] = time.perf_counter() - started

    record = new_record(
        "train", run_label(cfg), status="ok", meta=plain(cfg.meta), seed=int(cfg.seed),
        data=_data_summary(store, cfg), metrics=result.metrics,
        per_sequence=result.per_sequence.to_dict("records"),
        stages={n: {"key": r.entry.key, "path": str(r.entry.path), "cached": r.cached,
                    "seconds": r.seconds, "parameters": r.parameters} for n, r in runs.items()},
        parameters={"counted": sum(runs[n].parameters for n in family.counted if n in runs),
                    **{n: r.parameters for n, r in runs.items()}},
        timings=timings, eval={"protocol": cfg.eval.protocol, "frames": result.frames,
                               "seconds_per_1000_frames": 1000 * result.seconds / max(result.frames, 1)},
        config=OmegaConf.to_container(cfg, resolve=True),
    )  # fmt: skip
    record["path"] = str(write_record(record, results_dir(cfg) / "runs"))
    loggers.final(record)
    return record


def _data_summary(store: MotionStore, cfg: DictConfig) -> dict:
    m = store.manifest
    return {
        "name": cfg.data.name, "source": cfg.data.get("source"), "protocol": m["protocol"],
        "variant": m["variant"], "counts": m["counts"], "frames": m["frames"], "store": str(store.path),
        "fingerprint": data_fingerprint(store, cfg.data), "tracked_joints": m["tracked_joints"],
        "synthetic": cfg.data.get("source") == "synthetic",
    }  # fmt: skip


def failure_record(cfg: DictConfig, error: BaseException) -> dict:
    """The record of a job that failed: its config and the error, so a sweep's table shows the gap."""
    import traceback

    from mmar.results import new_record, write_record

    record = new_record(
        "train", run_label(cfg), status="failed", meta=plain(cfg.meta), seed=int(cfg.seed),
        error=f"{type(error).__name__}: {error}", traceback=traceback.format_exc(),
        metrics={}, config=OmegaConf.to_container(cfg, resolve=False),
    )  # fmt: skip
    record["path"] = str(write_record(record, results_dir(cfg) / "runs"))
    return record
