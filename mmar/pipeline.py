"""The whole pipeline for one resolved config: prepare -> trained stages -> evaluation -> record.

Generic over model families (:mod:`mmar.families`): the family names its stages, what each is
trained from and how its trained networks become the predictor of the evaluation protocol. Every
stage goes through the content-addressed cache (:mod:`mmar.stage_cache`): trained once, reused by
every later job whose config leads to the same weights. A stage gets its upstream stages as frozen
networks read from their model files (:mod:`mmar.models.checkpoint`), never through a
LightningModule, and so does the evaluation.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import get_class
from omegaconf import DictConfig, OmegaConf
from torch import nn

from mmar.data.datamodule import MotionDataModule
from mmar.data.prepare import prepare
from mmar.data.store import MotionStore, StoreError
from mmar.distributed import Ranks, launch, launched_externally
from mmar.families import Family, StageSpec, get_family
from mmar.loggers import Loggers, StageHistory, cache_root
from mmar.models.precision import CHOICES as PRECISIONS
from mmar.stage_cache import StageEntry, locked, stage_entry
from mmar.stages.base import DatasetInfo
from mmar.stages.config import CADENCE
from mmar.training import fit_stage, make_trainer, resume_point, stage_precision
from mmar.utils import stable_hash

log = logging.getLogger(__name__)
WEIGHTS = ("trained", "official")  # conf/weights
# what a job's config holds besides its family's sections
COMMON = {"seed", "progress", "family", "stages", "meta", "paths", "prepare", "data", "trainer",
          "logger", "eval", "weights", "hydra", "callbacks"}  # fmt: skip

# What Lightning says about every fit that is expected here: the frozen upstream models are in eval
# mode on purpose, the store is memory-mapped (loader workers are optional), tiny runs log rarely,
# and a mid-epoch resume is exact (the DataModule restores its loader, mmar.data.resumable).
for message in (
    ".*module\\(s\\) in eval mode.*", ".*does not have many workers.*",
    ".*smaller than the logging interval.*", ".*isinstance\\(treespec, LeafSpec\\).*",
    ".*resuming from a checkpoint that ended before the epoch ended.*",
):  # fmt: skip
    warnings.filterwarnings("ignore", message=message)


def data_fingerprint(store: MotionStore, data: DictConfig) -> str:
    """What a trained stage depends on in the data: the sources' bytes, the features and the split."""
    m = store.manifest
    return stable_hash({
        "sources": {name: s["sha256"] for name, s in m["sources"].items()},
        "tracked": m["tracked_joints"], "skeleton": m["skeleton"]["rest_joints"],
        "features": m["feature_version"], "window": data.window,
        "validation": [data.val_fraction, data.val_on_test],
    })  # fmt: skip


def dataset_info(store: MotionStore, data: DictConfig) -> DatasetInfo:
    """What every stage is told about the data."""
    return DatasetInfo.of({
        "tracked_joints": list(store.tracked_joints), "rest_joints": store.manifest["skeleton"]["rest_joints"],
        "fps": int(data.fps), "window": int(data.window),
    })  # fmt: skip


@dataclass
class StageRun:
    entry: StageEntry
    cached: bool
    seconds: float
    parameters: int
    resumed: dict | None = None  # the checkpoint an interrupted training continued from


def trainable_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def without_unset(options: Mapping[str, Any], key: str, unset: Any) -> dict:
    """``options`` without ``key`` where it holds ``unset``, the value that trains as before the
    option existed: an option added after stage keys were first made is hashed only when set, so
    the keys from before it stay what they were (``fit.compile``, ``optim.fused``)."""
    return {k: v for k, v in options.items() if k != key or v != unset}


def stage_config(name: str, cfg: DictConfig) -> tuple[dict, dict, dict]:
    """A stage's resolved section (without ``fit``), its ``fit``, and what its cache key hashes:
    everything that changes the trained weights, not the cadence (:data:`CADENCE`)."""
    spec = get_family(cfg.family).stages[name]
    section = {**OmegaConf.to_container(cfg[spec.config_name(name)], resolve=True), **spec.fixed}
    fit = section.pop("fit")
    schedule = without_unset({k: v for k, v in fit.items() if k not in CADENCE}, "compile", False)
    precision = stage_precision(cfg.trainer, fit)
    stage = dict(section)
    if isinstance(stage.get("optim"), dict):
        stage["optim"] = without_unset(stage["optim"], "fused", None)
    hashed = {"stage": stage, "fit": schedule, "seed": cfg.seed, "precision": precision}
    revision = getattr(spec.section, "training_revision", lambda section: None)(section)
    if revision is not None:  # training the section does not show (absent: keys as before)
        hashed["revision"] = revision
    if cfg.get("callbacks"):  # a callback may change what is trained (early stopping, ...)
        hashed["callbacks"] = OmegaConf.to_container(cfg.callbacks, resolve=True)
    return section, fit, hashed


def find_entry(
    name: str, spec: StageSpec, cfg: DictConfig, store: MotionStore, upstream: Mapping
) -> StageEntry:
    """The cache entry of stage ``name`` trained from the ``upstream`` entries (done or not)."""
    hashed = stage_config(name, cfg)[2]
    keys = {u: upstream[u].key for u in spec.upstream}
    return stage_entry(cache_root(cfg), name, hashed, data_fingerprint(store, cfg.data), keys)


def datamodule(module, spec: StageSpec, store: MotionStore, cfg: DictConfig, fit: Mapping):
    """Random training windows and whole validation sequences, or the stage's own data."""
    data = cfg.data
    common = dict(
        batch_size=fit["batch_size"], num_workers=data.num_workers, val_fraction=data.val_fraction,
        val_on_test=data.val_on_test, max_val_sequences=fit.get("val_sequences"),
    )  # fmt: skip
    if spec.feeds_itself:  # the refiner trains on its upstream's generated inputs
        return module.datamodule(store, **common)
    return MotionDataModule(
        store, window=data.window, windows_per_sequence=fit["windows_per_sequence"],
        pin_memory=data.pin_memory, **common,
    )  # fmt: skip


def stage_callbacks(cfg: DictConfig) -> list:
    """The job's own Lightning callbacks (``callbacks:``, instantiated for every stage's fit)."""
    from hydra.utils import instantiate

    return [instantiate(spec) for spec in (cfg.get("callbacks") or {}).values()]


def stage_module(name: str, spec: StageSpec, cfg: DictConfig, store: MotionStore, runs, entry):
    """Stage ``name``'s LightningModule on its trained upstream networks."""
    section = stage_config(name, cfg)[0]
    upstream = {u: runs[u].entry.load() for u in spec.upstream}
    extra = {"cache_dir": str(entry.path / "inputs")} if spec.feeds_itself else {}
    stage_cls = get_class(section["_target_"])
    return stage_cls(section, dataset_info(store, cfg.data), **upstream, **extra)


def train_stage(
    name: str, spec: StageSpec, cfg: DictConfig, store: MotionStore, runs, entry: StageEntry,
    resume: Path | None, loggers: Sequence = (), progress: bool = False,
) -> L.LightningModule:  # fmt: skip
    """Fit stage ``name`` into ``entry`` (from checkpoint ``resume`` if given): the same on every
    rank of a DDP job but for the loggers and the progress bar (rank 0's)."""
    fit = stage_config(name, cfg)[1]
    L.seed_everything(cfg.seed, workers=True)
    module = stage_module(name, spec, cfg, store, runs, entry)
    if fit.get("compile"):
        module.export().compile()  # in place: the state dict keeps its keys
    trainer = make_trainer(entry, cfg.trainer, fit, list(loggers), stage_callbacks(cfg), progress)
    fit_stage(module, datamodule(module, spec, store, cfg, fit), entry, trainer, resume)
    return module


def run_stage(
    name: str, spec: StageSpec, cfg: DictConfig, store: MotionStore, runs: dict, loggers,
    ranks: Ranks | None = None,
) -> StageRun:  # fmt: skip
    """Train one stage unless its cache entry is already done; return the entry and what it cost.

    On several processes rank 0 decides and publishes it; the others follow (:mod:`mmar.distributed`)."""
    ranks = ranks or Ranks()
    fit = stage_config(name, cfg)[1]
    entry = find_entry(name, spec, cfg, store, {u: runs[u].entry for u in spec.upstream})
    step = f"stage-{name}"
    with locked(entry):
        if entry.done:
            ranks.publish(step, {"train": False, "key": entry.key, "path": str(entry.path)})
            log.info("stage %s: reusing %s", name, entry.path)
            info = entry.info
            loggers.stage_done(
                name, info.get("parameters", 0), info.get("wandb_run") or str(entry.path),
                history=entry.history_file,
            )  # fmt: skip
            # a cached stage's record still says whether its training was resumed
            return StageRun(entry, True, 0.0, info.get("parameters", 0), info.get("resumed"))
        resume, resumed = resume_point(entry)
        ranks.publish(step, {
            "train": True, "key": entry.key, "path": str(entry.path),
            "resume": None if resume is None else str(resume),
        })  # fmt: skip
        log.info("stage %s: training, %d epochs (%s)", name, fit["epochs"], entry.path)
        started = time.perf_counter()
        stage_loggers = [*loggers(name), StageHistory(entry.history_file)]
        module = train_stage(
            name, spec, cfg, store, runs, entry, resume, stage_loggers, progress=cfg.progress
        )
        seconds = time.perf_counter() - started
        log.info("stage %s: trained in %.0f s", name, seconds)
        parameters = trainable_parameters(module)
        info = {
            "parameters": parameters, "seconds": seconds, "epochs": fit["epochs"],
            "resumed": resumed, "processes": ranks.world,
        }  # fmt: skip
        entry.save(module.export(), {**info, "wandb_run": loggers.run_reference()})
        loggers.stage_done(name, parameters, None)
    ranks.publish(f"saved-{name}", {})
    return StageRun(entry, False, seconds, parameters, resumed)


def follow_stage(
    name: str, spec: StageSpec, cfg: DictConfig, store: MotionStore, runs: dict, ranks: Ranks
) -> StageRun:
    """A rank other than 0: train the stage with rank 0 if it trains it, writing nothing (no
    loggers; Lightning saves checkpoints from rank 0 only), and wait until rank 0 saved it."""
    decision = ranks.follow(f"stage-{name}")
    entry = StageEntry(name, decision["key"], Path(decision["path"]))
    if decision["train"]:
        resume = Path(decision["resume"]) if decision["resume"] else None
        train_stage(name, spec, cfg, store, runs, entry, resume)
        ranks.follow(f"saved-{name}")
    return StageRun(entry, not decision["train"], 0.0, 0)


def trained_stages(cfg: DictConfig, store: MotionStore) -> dict[str, StageRun]:
    """The config's stages without training any: imported (``weights=official``) or cached."""
    if cfg.weights.source == "official":
        from mmar.official import official_entries

        entries = official_entries(cfg, cache_root(cfg))
    else:
        family, entries = get_family(cfg.family), {}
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
    return evaluated_models(cfg, trained_stages(cfg, store))


def evaluated_models(cfg: DictConfig, runs: Mapping[str, StageRun]):
    """The family's predictor and refiner of ``runs``' networks, on the evaluation device."""
    networks = {name: run.entry.load() for name, run in runs.items()}
    predictor, refiner = get_family(cfg.family).predictor(networks, cfg)
    device = eval_device(cfg)
    return predictor.to(device), None if refiner is None else refiner.to(device)


def eval_device(cfg: DictConfig) -> torch.device:
    """``eval.device``; ``auto``: the GPU when the trainer uses one (and CUDA is there), else CPU."""
    wanted = cfg.eval.get("device") or "auto"
    if wanted == "auto":
        gpu = cfg.trainer.accelerator == "gpu" and torch.cuda.is_available()
        wanted = "cuda" if gpu else "cpu"
    return torch.device(wanted)


class ConfigError(ValueError):
    """A config that cannot run, found before any work starts: the job writes no record."""


def check_config(cfg: DictConfig) -> Family:
    """The job's family, its stages and weights are consistent, and it holds no other sections."""
    try:
        return _check_config(cfg)
    except ValueError as error:
        raise ConfigError(str(error)) from None


def _check_config(cfg: DictConfig) -> Family:
    family = get_family(cfg.family)
    unknown = [s for s in cfg.stages if s not in family.stages]
    if unknown:
        raise ValueError(
            f"stages {unknown} are not stages of this model (has {list(family.stages)})"
        )
    missing = [s for s in family.predictor_stages if s not in cfg.stages]
    if missing:
        raise ValueError(
            f"stages={list(cfg.stages)}: the {family.name} predictor needs the stages "
            f"{list(family.predictor_stages)} (missing {missing})"
        )
    foreign = sorted(set(cfg) - COMMON - set(family.sections()))
    if foreign:
        raise ValueError(
            f"the config has sections {foreign}, which are not {family.name}'s (its stages: "
            f"{list(family.stages)}): an override or group (recipe, ablation) of another family"
        )
    for name in cfg.stages:
        section = cfg[family.stages[name].config_name(name)]
        refusal = get_class(section["_target_"]).not_compilable
        if section.fit.get("compile") and refusal:
            raise ValueError(f"{name}.fit.compile: {refusal}")
    from mmar.eval.sampling import check_samples

    check_samples(cfg.eval.get("samples", 1))  # before any training, not after it
    inference = cfg.eval.get("inference", "exact")
    if inference not in ("exact", *PRECISIONS):
        raise ValueError(f"eval.inference must be exact or one of {PRECISIONS}, got {inference!r}")
    if cfg.weights.source not in WEIGHTS:
        raise ValueError(f"weights.source must be one of {WEIGHTS}, got {cfg.weights.source!r}")
    if cfg.weights.source == "official" and cfg.family != "motionmar":
        raise ValueError(f"weights=official: the release is MotionMAR's, not {cfg.family}'s")
    return family


def start_ranks(cfg: DictConfig) -> Ranks:
    """This job's processes (:func:`mmar.distributed.launch`): one unless the trainer asks for
    more. Lightning's own launcher reruns the command line in each new process, which in a
    local multirun would run the whole sweep in every one of them: refused."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    ranks = launch(cfg.trainer, cache_root(cfg))
    if ranks.world > 1 and HydraConfig.initialized() and not launched_externally():
        hydra = HydraConfig.get()
        if hydra.mode == RunMode.MULTIRUN:
            raise ConfigError(
                f"{ranks.world} processes per job in a local multirun: run the jobs one at a "
                "time, or submit them with hydra/launcher=slurm (one task per GPU)"
            )
    return ranks


def follow_stages(cfg: DictConfig, family: Family, ranks: Ranks) -> None:
    """A rank other than 0: the store rank 0 prepared, then each stage as rank 0 decides."""
    if cfg.weights.source == "official":  # imported by rank 0: nothing to train
        ranks.close()
        return
    prepared = ranks.follow("prepare")
    if "error" in prepared:
        raise ConfigError(prepared["error"])
    store, runs = MotionStore.open(prepared["store"]), {}
    for name in cfg.stages:
        runs[name] = follow_stage(name, family.stages[name], cfg, store, runs, ranks)
    ranks.close()


def run(cfg: DictConfig, loggers: Loggers | None = None) -> dict | None:
    """Prepare, train every stage of ``cfg.stages`` (or reuse it), evaluate, write the record.

    Test metrics that are not all finite make the record ``failed`` (:func:`train_record`) and
    raise :class:`mmar.results.RunFailed` carrying it, after it is written. On several processes
    (``trainer.devices``) the ranks other than 0 only train: they return None."""
    from mmar.loggers import output_dir

    started = time.perf_counter()
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.seed"):
        logging.getLogger(name).setLevel(logging.WARNING)  # per-fit chatter; errors still show
    family = check_config(cfg)
    ranks = start_ranks(cfg)
    if not ranks.main:  # another process of a DDP job: it trains with rank 0, nothing else
        follow_stages(cfg, family, ranks)
        return None
    try:
        return evaluated_run(cfg, family, ranks, loggers or Loggers(cfg, output_dir(cfg)), started)
    except BaseException as error:
        ranks.abort(error)
        raise


def evaluated_run(cfg: DictConfig, family: Family, ranks: Ranks, loggers, started: float) -> dict:
    """:func:`run` on rank 0 (the only one on one process)."""
    from mmar.eval.evaluate import Evaluator
    from mmar.results import RunFailed, train_record

    timings = {}
    try:
        store = prepare(cfg.data, cache_root(cfg), cfg.prepare.workers, progress=cfg.progress)
    except StoreError as error:  # the data cannot be prepared at all: nothing to record
        ranks.publish("prepare", {"error": str(error)})
        raise ConfigError(str(error)) from None
    ranks.publish("prepare", {"store": str(store.path)})
    timings["prepare"] = time.perf_counter() - started
    runs: dict[str, StageRun] = {}
    if cfg.weights.source == "official":  # imported: nothing to train
        runs = trained_stages(cfg, store)
    for name in cfg.stages:
        if name not in runs:
            runs[name] = run_stage(name, family.stages[name], cfg, store, runs, loggers, ranks)
        timings[name] = runs[name].seconds
    ranks.close()

    predictor, refiner = evaluated_models(cfg, runs)
    e = cfg.eval
    from mmar.eval.sampling import check_samples

    draws = check_samples(e.samples)  # N draws beside the published evaluation (checked above)
    evaluator = Evaluator(
        predictor, refiner, protocol=e.protocol, window=cfg.data.window,
        batch_windows=e.batch_windows, fps=cfg.data.fps, gt_rotations=e.gt_rotations,
    )  # fmt: skip
    result = evaluator.evaluate(store.split("test"), e.max_sequences, progress=cfg.progress)
    timings["evaluate"] = result.seconds
    multimodality = None
    if draws:  # N reconstructions of each test sequence, beside the published evaluation
        test = store.split("test")
        multimodality = family.multimodality(
            predictor, evaluator, test, cfg, e.max_sequences, cfg.progress
        )
        timings["multimodality"] = multimodality["seconds"]
    timings["total"] = time.perf_counter() - started
    record = train_record(
        cfg, family, store, data_fingerprint(store, cfg.data), runs, result, timings,
        multimodality,
    )  # fmt: skip
    if record["status"] != "ok":  # non-finite test metrics: recorded as failed, the job fails
        loggers.final(record)
        raise RunFailed(record)
    if loggers.run() is not None:
        loggers.image("test/reconstruction", *reconstruction(evaluator, store, result, loggers))
    loggers.final(record)
    return record


def reconstruction(evaluator, store: MotionStore, result, loggers: Loggers) -> tuple[Path, str]:
    """The test sequence of median MPJPE drawn as ground truth above prediction (a PNG)."""
    from mmar.viz import comparison_strip

    scores = result.per_sequence["mpjpe"]
    index = int((scores - scores.median()).abs().to_numpy().argmin())
    name, mpjpe = result.per_sequence["name"][index], float(scores[index])
    motion = evaluator.sequence_motion(store.split("test"), index)
    caption = f"{name}: MPJPE {mpjpe:.2f} cm (the test sequence of median MPJPE)"
    out = loggers.output_dir / "reconstruction.png"
    strip = comparison_strip(
        motion.gt_positions.cpu().numpy(), motion.pred_positions.cpu().numpy(), evaluator.fps,
        out, caption,
    )  # fmt: skip
    return strip, caption
