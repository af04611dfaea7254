"""Model families: what a family trains and how its trained networks become a predictor.

A :class:`Family` declares its stages in training order: each stage's config section (a dataclass:
the only place its defaults live), the stages it is trained from (handed to it as frozen networks
under their stage names) and whether it makes its own training data (the refiners). It also says
how its trained networks become the predictor and refiner of the evaluation protocol, its test-time
settings (``eval:``), which stages the paper counts, and how its predictor draws several
reconstructions of one input (``eval.samples``, :mod:`mmar.eval.sampling`). The pipeline
(:mod:`mmar.pipeline`) is generic over families; ``conf/model/<family>.yaml`` picks one.

:func:`register` puts every section dataclass into Hydra's ConfigStore (group ``schema``), so a
family's YAML carries only what differs from the dataclasses, and a key or type that is not in
them fails when the config is composed.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig
from torch import nn


@dataclass(frozen=True)
class StageSpec:
    section: type  # the config section's dataclass; its _target_ is the stage class
    upstream: tuple[str, ...] = ()
    # the stage builds its own data (stage.datamodule) and keeps files in its entry
    feeds_itself: bool = False
    config: str | None = None  # the section's name in the config; None: the stage's name
    fixed: Mapping[str, Any] = field(default_factory=dict)  # values the stage sets in its section

    def config_name(self, stage: str) -> str:
        return self.config or stage


# the family's trained networks by stage name, the job's config -> (predictor, refiner or None)
PredictorBuilder = Callable[[Mapping[str, nn.Module], DictConfig], tuple[nn.Module, Any]]
# the family's evaluated predictor, the job's config -> its mmar.eval.sampling.Sampler list
SamplerBuilder = Callable[[nn.Module, DictConfig], list]


@dataclass(frozen=True)
class Family:
    name: str
    stages: dict[str, StageSpec]
    eval: type  # the family's eval: section (the shared protocol fields + its test-time settings)
    predictor: PredictorBuilder
    predictor_stages: tuple[str, ...]  # what the predictor is made of (every job trains them)
    counted: tuple[str, ...] = field(default=())  # stages whose parameters the paper reports
    samplers: SamplerBuilder | None = None  # None: its predictor cannot draw (no eval.samples)

    def multimodality(
        self, predictor, evaluator, split, cfg: DictConfig, max_sequences: int | None = None,
        progress: bool = False, save_dir=None,
    ) -> dict:  # fmt: skip
        """The record's block of ``cfg.eval.samples`` draws of each sequence of ``split`` (its
        first ``max_sequences``) by the family's samplers (:mod:`mmar.eval.sampling`)."""
        from mmar.eval.sampling import multimodality

        if self.samplers is None:
            raise ValueError(
                f"eval.samples={cfg.eval.samples}: {self.name}'s predictor cannot draw samples"
            )
        samplers = self.samplers(predictor, cfg)
        return multimodality(
            evaluator, samplers, split, cfg.eval.samples, int(cfg.seed), max_sequences, progress,
            save_dir,
        )  # fmt: skip

    def sections(self) -> dict[str, type]:
        """The config sections, by name, and their dataclasses (two stages may share one)."""
        return {spec.config_name(name): spec.section for name, spec in self.stages.items()}


def families() -> dict[str, Family]:
    from mmar.families.motionmar import MOTIONMAR
    from mmar.families.sage import SAGE

    return {f.name: f for f in (MOTIONMAR, SAGE)}


def get_family(name: str) -> Family:
    known = families()
    if name not in known:
        raise ValueError(f"family={name!r} unknown; known: {', '.join(known)}")
    return known[name]


def register() -> None:
    """Every family's section dataclasses as Hydra structured configs: ``schema/<stage>`` and
    ``schema/<family>_eval`` (conf/family/<family>.yaml puts them under their sections)."""
    store = ConfigStore.instance()
    for family in families().values():
        for name, section in family.sections().items():
            store.store(group="schema", name=name, node=section)
        store.store(group="schema", name=f"{family.name}_eval", node=family.eval)
