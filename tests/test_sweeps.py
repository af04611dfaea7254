"""Every sweep in sweeps/ composes each of its jobs, labels them for the tables, and together the
sweeps produce every method of every paper table."""

from __future__ import annotations

import itertools

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

import mmar.config  # noqa: F401  (resolvers)
from mmar.paths import CONF_DIR
from mmar.tables import SPECS, method_name
from tests.conftest import job_overrides

SWEEPS = CONF_DIR.parent / "sweeps"
NAMES = sorted(p.stem for p in SWEEPS.glob("*.yaml"))


def sweep_jobs(name: str, *overrides: str) -> list:
    """The configs `python train.py -m -cd sweeps -cn <name> <overrides>` runs, one per job."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(SWEEPS), version_base="1.3"):
        base = [f"hydra.searchpath=[file://{CONF_DIR}]", *overrides]
        params = compose(name, base, return_hydra_config=True).hydra.sweeper.params
        # Hydra's own parser, as the basic sweeper reads them (ranges, quoted commas, choice())
        parsed = OverridesParser.create().parse_overrides([f"{k}={v}" for k, v in params.items()])
        grid = [
            [f"{o.key_or_group}={v}" for v in o.sweep_string_iterator()]
            if o.is_sweep_override()
            else [f"{o.key_or_group}={o.get_value_element_as_str()}"]
            for o in parsed
        ]
        return [compose(name, [*base, *job]) for job in itertools.product(*grid)]


def test_there_is_a_sweep_per_paper_table():
    assert {"ablation", "scales", "spatial", "sage_tmt", "appendix"} <= set(NAMES)
    assert {"main_s1", "main_s2", "main_s3", "gorp"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_a_sweep_runs_the_published_sizes_and_labels_its_jobs(name):
    jobs = sweep_jobs(name)
    assert len(jobs) >= 2
    for cfg in jobs:
        assert cfg.meta.sweep == name
        assert cfg.meta.experiment.startswith("paper_")
    labels = {(cfg.meta.model, cfg.meta.ablation, cfg.seed) for cfg in jobs}
    assert len(labels) == len(jobs), "two jobs of the sweep would write the same table row"


@pytest.mark.parametrize("name", NAMES)
def test_a_sweep_composes_and_resolves_at_quickstart_sizes(name, tmp_path):
    extra = ["data=gorp_sim"] if name == "gorp" else []
    for cfg in sweep_jobs(name, "experiment=quickstart", *extra, *job_overrides(tmp_path)):
        assert cfg.meta.experiment == "quickstart" and cfg.data.source in ("synthetic", "gorp_sim")
        OmegaConf.to_container(cfg, resolve=True)  # every interpolation of the job resolves


def test_the_sweeps_produce_every_method_of_the_paper_tables():
    produced = {
        method_name(cfg.meta.model, cfg.meta.ablation) for n in NAMES for cfg in sweep_jobs(n)
    }
    for spec in SPECS:
        missing = set(spec.methods) - produced
        assert not missing, f"table {spec.name}: no sweep runs {sorted(missing)}"


def test_the_s2_sweep_tracks_the_pelvis_and_s3_averages_seeds():
    assert all(list(cfg.data.tracked_joints) == [0, 15, 20, 21] for cfg in sweep_jobs("main_s2"))
    assert {cfg.seed for cfg in sweep_jobs("main_s3")} == {0, 1, 2}
