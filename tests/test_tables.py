"""``mmar tables``: records -> (setting, method) -> paper tables beside the published numbers."""

from __future__ import annotations

import json
import re

import pytest

from mmar.paths import RESULTS_DIR
from mmar.results import new_record, write_record
from mmar.tables import cli, method_name, setting_of

PAPER = RESULTS_DIR / "paper" / "paper_results.csv"
METRICS = dict(mpjre=2.5, mpjre_body=2.1, root_re=1.0, mpjpe=3.0, hand_pe=1.0, upper_pe=1.3,
               lower_pe=5.5, root_pe=2.7, mpjve=17.0, jitter=600.0, gt_jitter=400.0)  # fmt: skip


def train(runs, data="amass_s1", ablation="none", seed=0, model="motionmar", **metrics):
    synthetic = data == "synthetic"
    record = new_record(
        "train", f"{data}-{ablation}-{seed}", status="ok", seed=seed,
        meta={"model": model, "experiment": None, "ablation": ablation, "sweep": None},
        data={"name": data, "source": "synthetic" if synthetic else "amass",
              "synthetic": synthetic, "tracked_joints": [15, 20, 21]},
        metrics={**METRICS, **metrics}, parameters={"counted": 42_000_000},
    )  # fmt: skip
    return write_record(record, runs)


def failed(runs, data="amass_s1", ablation="none", error="RuntimeError: CUDA out of memory"):
    record = new_record(
        "train", "failed", status="failed", seed=1, error=error, metrics={},
        meta={"model": "motionmar", "ablation": ablation}, config={"data": {"name": data}},
    )  # fmt: skip
    write_record(record, runs)
    return record["id"]


def tables(tmp_path, *extra):
    code = cli(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"),
                "--paper", str(PAPER), "--bench", str(tmp_path / "bench.json"), *extra])  # fmt: skip
    assert code == 0
    return tmp_path / "out"


def markdown_rows(path) -> list[list[str]]:
    """The table's rows (header first); every row must have as many cells as the header."""
    lines = [line for line in path.read_text().splitlines() if line.startswith("|")]
    rows = [[c.strip() for c in line[1:-1].split("|")] for line in lines]
    assert all(len(row) == len(rows[0]) for row in rows), path.read_text()
    return [rows[0], *rows[2:]]  # without the alignment rule


def row(path, method: str, kind: str) -> dict[str, str]:
    header, *rows = markdown_rows(path)
    (found,) = [r for r in rows if r[0] == method and r[1].startswith(kind)]
    return dict(zip(header, found, strict=True))


@pytest.mark.parametrize(
    ("model", "ablation", "name"),
    [
        ("motionmar", "none", "MotionMAR"),
        ("motionmar", None, "MotionMAR"),
        ("motionmar", "no_mrn", "MotionMAR w/o MRN"),
        ("motionmar", "four_scales", "MotionMAR (Four Scales)"),
        ("motionmar", "causal_gru", "MotionMAR (causal GRU)"),
        ("sage", "none", "SAGE"),
        ("sage", "sage_tmt", "SAGE (TMT)"),
        ("sage_tmt", "none", "SAGE (TMT)"),
        ("motionmar_appendix", "none", "MotionMAR (appendix MAN)"),
        ("motionmar", "dropout", "MotionMAR [dropout]"),
        ("my_net", "none", "my_net"),
        ("motionmar_appendix", "no_mrn", "MotionMAR (appendix MAN) [no_mrn]"),
        ("sage", "no_mrn", "SAGE [no_mrn]"),
        (None, None, "unknown model"),
    ],
)
def test_methods_from_model_and_ablation(model, ablation, name):
    assert method_name(model, ablation) == name


def test_settings_keep_other_data_apart():
    assert setting_of({"name": "amass_s1", "source": "amass"}) == "s1"
    assert setting_of({"name": "gorp"}) == "gorp"
    assert (
        setting_of({"name": "synthetic", "source": "synthetic", "synthetic": True}) == "synthetic"
    )
    assert setting_of({"name": "amass_s1", "synthetic": True}) == "amass_s1-synthetic"
    assert setting_of({"name": "cmu", "source": "cmu"}) == "cmu"
    four = {"name": "synthetic", "source": "synthetic", "tracked_joints": [0, 15, 20, 21]}
    assert setting_of(four) == "synthetic+pelvis"  # sweeps/main_s2 at quickstart sizes
    assert setting_of({**four, "tracked_joints": [15, 20, 21]}) == "synthetic"


def test_seeds_are_averaged_jitter_scaled_and_compared(tmp_path):
    for seed, (mpjpe, jitter) in enumerate([(2.0, 500.0), (3.0, 600.0), (4.0, 700.0)]):
        train(tmp_path / "runs", seed=seed, mpjpe=mpjpe, jitter=jitter)
    out = tables(tmp_path)
    ours, delta = (
        row(out / "main_s1.md", "MotionMAR", "ours"),
        row(out / "main_s1.md", "MotionMAR", "Δ"),
    )
    assert ours[""] == "ours, n=3"
    assert ours["MPJPE [cm]"] == "3.00 ± 1.00" and ours["Jitter [10^2 m/s^3]"] == "6.00 ± 1.00"
    assert ours["MPJRE [deg]"] == "2.50 ± 0.00"
    assert delta["MPJPE [cm]"] == "+0.18" and delta["Jitter [10^2 m/s^3]"] == "+0.83"
    # Every paper row of S1, as published: 107.1 stays 107.1, not 107.10.
    _, *rows = markdown_rows(out / "main_s1.md")
    assert len([r for r in rows if r[1] == "paper"]) == 12
    assert row(out / "main_s1.md", "HiPART", "paper")["Jitter [10^2 m/s^3]"] == "107.1"
    one = tmp_path / "one"
    train(one / "runs", mpjpe=2.5)
    assert row(tables(one) / "main_s1.md", "MotionMAR", "ours")["MPJPE [cm]"] == "2.50"


def test_official_weights_sit_under_the_papers_motionmar_row_with_their_difference(tmp_path):
    train(tmp_path / "runs", model="motionmar_official", mpjpe=2.9)
    train(tmp_path / "runs", mpjpe=3.4)
    train(tmp_path / "runs", mpjpe=3.6, seed=1)
    out = tables(tmp_path) / "main_s1.md"
    methods = [(r[0], r[1]) for r in markdown_rows(out)[1:]]
    at = methods.index(("MotionMAR", "paper"))
    assert methods[at + 1 : at + 5] == [
        ("MotionMAR", "ours, n=2"), ("MotionMAR", "Δ ours − paper"),
        ("MotionMAR (official weights)", "ours, n=1"),
        ("MotionMAR (official weights)", "Δ ours − paper"),
    ]  # fmt: skip
    assert row(out, "MotionMAR (official weights)", "Δ")["MPJPE [cm]"] == "+0.08"  # paper 2.82
    assert row(out, "MotionMAR", "ours")["MPJPE [cm]"] == "3.50 ± 0.14"  # not pooled together


def test_the_paper_recipe_is_a_method_of_its_own(tmp_path):
    record = json.loads(train(tmp_path / "runs", mpjpe=4.0).read_text())
    meta, metrics = {**record["meta"], "recipe": "paper"}, {**record["metrics"], "mpjpe": 5.0}
    write_record({**record, "id": record["id"] + "-paper", "meta": meta, "metrics": metrics},
                 tmp_path / "runs")  # fmt: skip
    out = tables(tmp_path) / "main_s1.md"
    assert row(out, "MotionMAR (paper recipe)", "ours")["MPJPE [cm]"] == "5.00"
    assert row(out, "MotionMAR", "ours")["MPJPE [cm]"] == "4.00"  # the release recipe's own row


def test_mmar_evaluate_of_a_trained_model_takes_the_models_label_and_recipe(tmp_path):
    record = new_record(
        "evaluate", "trained", predictor="trained", protocol="online", split="test", seed=3,
        meta={"model": "motionmar", "ablation": "no_mrn", "recipe": "paper"},
        data={"name": "amass_s1", "source": "amass", "tracked_joints": [15, 20, 21]},
        metrics={**METRICS, "mpjpe": 6.5},
    )  # fmt: skip
    write_record(record, tmp_path / "runs")
    out = tables(tmp_path) / "main_s1.md"
    assert row(out, "MotionMAR w/o MRN (paper recipe)", "ours")["MPJPE [cm]"] == "6.50"


def test_a_rerun_of_a_seed_replaces_the_older_record(tmp_path):
    runs = tmp_path / "runs"
    for stamp, mpjpe in (("20250101-000000", 9.0), ("20250102-000000", 2.0)):
        record = json.loads(train(runs, mpjpe=mpjpe).read_text())
        (runs / f"{record['id']}.json").unlink()
        write_record({**record, "id": f"{stamp}-train-{mpjpe}"}, runs)
    ours = row(tables(tmp_path) / "main_s1.md", "MotionMAR", "ours")
    assert ours[""] == "ours, n=1" and ours["MPJPE [cm]"] == "2.00"


def test_synthetic_records_never_enter_an_amass_table(tmp_path):
    runs = tmp_path / "runs"
    train(runs, mpjpe=2.0)
    train(runs, data="synthetic", mpjpe=9.0, seed=0)
    train(runs, data="synthetic", ablation="no_mrn", mpjpe=9.0)
    record = json.loads(train(runs, mpjpe=9.0, seed=5).read_text())
    write_record(
        {**record, "id": record["id"] + "x", "data": {"name": "amass_s1", "synthetic": True}}, runs
    )
    (runs / f"{record['id']}.json").unlink()
    out = tables(tmp_path)
    assert "9.00" not in (out / "main_s1.md").read_text()
    assert row(out / "main_s1.md", "MotionMAR", "ours")[""] == "ours, n=1"
    assert not (out / "ablation_s1.md").exists()
    for name in ("main_synthetic", "ablation_synthetic", "main_amass_s1-synthetic"):
        text = (out / f"{name}.md").read_text()
        assert "NOT comparable" in text and "| Δ" not in text
    assert row(out / "main_synthetic.md", "MotionMAR", "paper")["MPJPE [cm]"] == "2.82"
    assert row(out / "main_synthetic.md", "MotionMAR w/o MRN", "ours")["MPJPE [cm]"] == "9.00"


def test_difference_only_where_the_paper_reports_the_table(tmp_path):
    runs = tmp_path / "runs"
    train(runs, ablation="no_mrn", mpjve=40.0)
    train(runs, data="amass_s2", ablation="no_mrn", mpjve=40.0)
    out = tables(tmp_path)
    assert row(out / "ablation_s1.md", "MotionMAR w/o MRN", "Δ")["MPJVE [cm/s]"] == "-3.90"
    assert row(out / "ablation_s1.md", "MotionMAR w/o MRN", "paper")["MPJVE [cm/s]"] == "43.9"
    s2 = (out / "ablation_s2.md").read_text()
    assert "| Δ" not in s2 and "reports this table on S1" in s2
    assert not (out / "main_s2.md").read_text().count("w/o MRN")  # variants stay in their table
    assert (out / "main_s2.md").exists() and not (out / "scales_s1.md").exists()


def test_failed_runs_are_in_no_table_and_baselines_and_unknowns_listed(tmp_path, capsys):
    runs = tmp_path / "runs"
    train(runs)
    run_id = failed(runs, ablation="no_sac", error="RuntimeError: CUDA out of memory\n  in MAN")
    failed(runs, data="gorp")
    train(runs, model="my_net")
    evaluate = {
        "protocol": "online",
        "split": "test",
        "data": {"name": "amass_s1"},
        "metrics": METRICS,
    }
    write_record(new_record("evaluate", predictor="mean_pose", **evaluate), runs)
    write_record(new_record("evaluate", predictor="ground_truth", **evaluate), runs)
    out = tables(tmp_path)
    assert not (out / "ablation_s1.md").exists() and not (out / "main_gorp.md").exists()
    assert all(run_id not in p.read_text() for p in out.glob("*_*.md"))
    assert (
        f"- {run_id} (s1, MotionMAR w/o SAC, seed 1): RuntimeError: CUDA out of memory in MAN"
        in (out / "README.md").read_text()
    )
    main = [r[0] for r in markdown_rows(out / "main_s1.md")[1:] if r[1].startswith("ours")]
    assert main == ["MotionMAR", "Mean pose (ours)", "my_net"]
    capsys.readouterr()
    assert cli(["--runs", str(runs), "--failed"]) == 0
    listed = capsys.readouterr().out
    assert run_id in listed and "2 failed of 6 records" in listed


def test_different_experiments_and_protocols_never_share_a_row(tmp_path):
    """The shipped records plus a smoke run and an offline-protocol run of the default config:
    every shipped row is unchanged, the extra runs get tables of their own."""
    shipped, mixed = tmp_path / "shipped", tmp_path / "mixed"
    records = [json.loads(p.read_text()) for p in sorted((RESULTS_DIR / "runs").glob("*.json"))]
    for record in records:
        write_record(record, shipped / "runs")
        write_record(record, mixed / "runs")
    (default,) = [r for r in records if r["meta"] == {**r["meta"], "sweep": None, "ablation": "none"}
                  and r["meta"]["model"] == "motionmar" and r["seed"] == 0 and r["data"]["name"] == "synthetic"]  # fmt: skip
    smoke = json.loads(json.dumps(default))
    smoke["config"]["tokenizer"]["model"]["width"] = 64
    smoke["meta"]["experiment"] = smoke["config"]["meta"]["experiment"] = "smoke"
    offline = json.loads(json.dumps(default))
    offline["config"]["eval"]["protocol"] = "offline"
    for i, (extra, mpjpe) in enumerate(((smoke, 40.0), (offline, 50.0))):
        extra.pop("comparable", None)
        extra["id"] = f"29991231-00000{i}-train-extra"
        extra["metrics"] = {**extra["metrics"], "mpjpe": mpjpe}
        write_record(extra, mixed / "runs")
    before, after = tables(shipped), tables(mixed)
    for path in before.glob("*_*.md"):
        assert (after / path.name).read_text() == path.read_text(), path.name
    added = {p.name for p in after.glob("*_*.md")} - {p.name for p in before.glob("*_*.md")}
    assert {"main_synthetic_smoke.md", "main_synthetic_quickstart-offline.md"} <= added
    row = f"| MotionMAR | ours, n=1 | {default['metrics']['mpjre']:.2f} | 40.00"  # its MPJRE, our MPJPE
    assert row in (after / "main_synthetic_smoke.md").read_text()
    assert "experiment smoke; protocol online" in (after / "main_synthetic_smoke.md").read_text()


def test_records_of_one_experiment_with_another_config_get_a_row_of_their_own(tmp_path):
    runs = tmp_path / "runs"
    for seed, lr in ((0, 1e-3), (1, 1e-3), (2, 5e-3)):
        record = json.loads(train(runs, seed=seed, mpjpe=2.0 + seed).read_text())
        record["config"] = {
            "seed": seed,
            "generator": {"optim": {"lr": lr}, "fit": {"log_every": seed}},
        }
        (runs / f"{record['id']}.json").write_text(json.dumps(record))
    rows = [
        r for r in markdown_rows(tables(tmp_path) / "main_s1.md")[1:] if r[1].startswith("ours")
    ]
    assert (rows[0][0], rows[0][1]) == ("MotionMAR", "ours, n=2")  # log_every is not config
    assert rows[1][0].startswith("MotionMAR [config ") and rows[1][1] == "ours, n=1"


def test_efficiency_takes_params_from_records_and_speed_from_the_bench(tmp_path):
    train(tmp_path / "runs")
    bench = {"device": "cpu", "threads": 2, "soft": {
        "flops_per_window": {"man": 1.0e9, "man_plus_decoder": 1.5e9},
        "timing": {"256": {"windows_per_second": 900.0}, "1": {"windows_per_second": 40.0}}}}  # fmt: skip
    (tmp_path / "bench.json").write_text(json.dumps(bench))
    path = tables(tmp_path) / "efficiency_s1.md"
    ours, measured = row(path, "MotionMAR", "ours"), row(path, "MotionMAR", "bench")
    delta = row(path, "MotionMAR", "Δ")
    assert ours["Params [M]"] == "42.00" and ours["FPS"] == "–"
    assert measured[""] == "bench, CPU, 2 threads" and measured["GFLOPs"] == "1.50"
    assert measured["FPS"] == "40.00"  # batch 1: one window per output frame, as when streaming
    assert (delta["Params [M]"], delta["GFLOPs"], delta["FPS"]) == ("-0.36", "+0.03", "–")
    assert "RTX 4090" in path.read_text()


def test_markdown_and_latex_have_one_cell_per_column(tmp_path):
    runs = tmp_path / "runs"
    for ablation in ("none", "no_tmt", "two_scales", "raw_multiscale"):
        train(runs, ablation=ablation)
    train(runs, data="gorp")
    out = tables(tmp_path)
    stems = {p.stem for p in out.glob("*.md")} - {"README"}
    assert stems == {
        "main_s1",
        "ablation_s1",
        "scales_s1",
        "appendix_s1",
        "efficiency_s1",
        "main_gorp",
        "efficiency_gorp",
    }
    assert markdown_rows(out / "main_gorp.md")[0] == ["Method", "", "MPJPE [cm]", "MPJVE [cm/s]"]
    for stem in stems:
        header, *rows = markdown_rows(out / f"{stem}.md")
        tex = (out / f"{stem}.tex").read_text()
        assert tex.startswith(r"\begin{table}") and tex.rstrip().endswith(r"\end{table}")
        (spec,) = re.findall(r"\\begin\{tabular\}\{(\w+)\}", tex)
        body = tex.split(r"\toprule")[1].split(r"\bottomrule")[0]
        lines = [line for line in body.splitlines() if line.endswith(r"\\")]
        assert len(spec) == len(header) and len(lines) == len(rows) + 1
        assert all(line.count(" & ") == len(header) - 1 for line in lines)
        assert "_" not in body.replace(r"\_", "")
    assert r"Jitter [10$^{2}$ m/s$^{3}$]" in (out / "ablation_s1.tex").read_text()
    one_seed = (out / "main_s1.tex").read_text().split(r"\bottomrule")[0]
    assert "MotionMAR & ours, n=1 & 2.50 &" in one_seed and r"$\pm$" not in one_seed


def test_no_records_writes_nothing(tmp_path, capsys):
    (tmp_path / "runs").mkdir()
    assert cli(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 0
    assert "no usable results records" in capsys.readouterr().out
    assert not (tmp_path / "out").exists()


def test_efficiency_shows_each_benchmarked_method(tmp_path):
    train(tmp_path / "runs")
    sage = {"benchmark": "sage", "device": "cuda", "flops_per_window": {"predictor": 4.2e9},
            "timing": {"16": {"windows_per_second": 50.0}, "1": {"windows_per_second": 12.5}}}  # fmt: skip
    (tmp_path / "sage.json").write_text(json.dumps(sage))
    code = cli(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"),
                "--paper", str(PAPER), "--bench", str(tmp_path / "sage.json")])  # fmt: skip
    assert code == 0
    path = tmp_path / "out" / "efficiency_s1.md"
    measured = row(path, "SAGE", "bench")
    assert (measured["GFLOPs"], measured["FPS"]) == ("4.20", "12.50")
    assert row(path, "SAGE", "Δ")["GFLOPs"] == "+0.09"  # against the paper's 4.11
    assert "mmar bench sage" in path.read_text()


def test_bad_inputs_are_named(tmp_path, capsys):
    train(tmp_path / "runs")
    (tmp_path / "paper.csv").write_text("table,method,MPJPE\ns1,X,1.0\n")
    args = ["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]
    assert cli([*args, "--paper", str(tmp_path / "paper.csv")]) == 2
    assert "paper.csv: not the paper's results CSV" in capsys.readouterr().err
    (tmp_path / "bench.json").write_text('{"soft": {}}')
    assert cli([*args, "--bench", str(tmp_path / "bench.json")]) == 2
    assert "bench.json: not a `mmar bench generator` or `mmar bench sage` result" in (
        capsys.readouterr().err
    )
    assert not (tmp_path / "out").exists()


def _draw(settings, mpjpe=(6.0, 5.0), apd=(2.0, 1.5, 4.0, 1.0), tokens=None, jitter=900.0):
    """A draw entry of a record's multimodality block (mean, best; APD all, lower, hands, root)."""
    return {
        "settings": settings,
        "metrics": {"mpjpe": dict(zip(("mean", "best"), mpjpe, strict=True)),
                    "lower_pe": {"mean": 8.0, "best": 7.0}, "jitter": {"mean": jitter}},
        "apd": dict(zip(("all", "lower", "hands", "root"), apd, strict=True)),
        "tokens": None if tokens is None else {"scales": [5, 10, 20][-len(tokens):], "differ": tokens},
    }  # fmt: skip


def drawn(runs, draws, ablation="none", model="motionmar", seed=0, samples=8, **metrics):
    """A train record with draws (eval.samples = ``samples``)."""
    record = json.loads(train(runs, data="synthetic", ablation=ablation, model=model, seed=seed,
                              **metrics).read_text())  # fmt: skip
    (runs / f"{record['id']}.json").unlink()
    block = {"samples": samples, "seed": seed, "draws": draws}
    write_record({**record, "multimodality": block, "comparable": f"drawn-{ablation}"}, runs)


TAU = {"mode": "sample", "top_k": 0, "top_p": 1.0, "guidance": 1.0}


def test_the_multimodality_table_shows_each_way_of_drawing_and_nothing_else_does(tmp_path):
    runs = tmp_path / "runs"
    train(runs, data="synthetic", mpjpe=5.0)  # no draws: the other tables', not this one's
    for seed, apd in ((0, 2.0), (1, 4.0)):
        drawn(runs, [_draw({**TAU, "tau": 1.0}, apd=(apd, 1.5, 4.0, 1.0), tokens=[0.1, 0.2, 0.3]),
                     _draw({**TAU, "tau": 2.75, "top_k": 50}, tokens=[0.5, 0.6, 0.7])],
              seed=seed, mpjpe=5.5)  # fmt: skip
    drawn(runs, [_draw({"noise": "fresh", "sample_steps": 5})], model="sage")
    drawn(runs, [_draw({"mode": "continuous"}, mpjpe=(7.0, 7.0), apd=(0, 0, 0, 0))],
          ablation="continuous_ae")  # fmt: skip
    drawn(runs, [_draw({**TAU, "tau": 1.0}, tokens=[0.25])], ablation="no_tmt")
    out = tables(tmp_path)
    table = out / "multimodality_synthetic.md"
    _, *rows = markdown_rows(table)
    assert [(r[0], r[1]) for r in rows] == [
        ("MotionMAR", "τ 1, N=8, n=2"), ("MotionMAR", "τ 2.75, top-k 50, N=8, n=2"),
        ("MotionMAR w/o TMT", "τ 1, N=8, n=1"),
        ("MotionMAR (continuous AE)", "regressed latents, N=8, n=1"),
        ("SAGE", "fresh noise, 5 DDIM steps, N=8, n=1"),
    ]  # fmt: skip
    cold = row(table, "MotionMAR", "τ 1,")
    assert cold["APD [cm]"] == "3.00 ± 1.41" and cold["APD lower [cm]"] == "1.50 ± 0.00"
    assert (
        cold["MPJPE mean [cm]"] == "6.00 ± 0.00" and cold["MPJPE best-of-N [cm]"] == "5.00 ± 0.00"
    )
    assert cold["MPJPE, test decoding [cm]"] == "5.50 ± 0.00"  # the record's own metric
    assert cold["Jitter mean [10^2 m/s^3]"] == "9.00 ± 0.00"
    assert cold["Tokens differing [%], coarse → fine"] == "10.0 / 20.0 / 30.0"
    assert row(table, "MotionMAR w/o TMT", "τ")["Tokens differing [%], coarse → fine"] == "25.0"
    assert row(table, "SAGE", "fresh")["Tokens differing [%], coarse → fine"] == "–"
    assert row(table, "MotionMAR (continuous AE)", "regressed")["APD [cm]"] == "0.00"
    assert "best-of-N: the lowest of them, chosen per sequence and per metric" in table.read_text()
    # records with draws are in no other table: the main one holds the one record without
    main = out / "main_synthetic.md"
    assert [(r[0], r[1]) for r in markdown_rows(main)[1:] if r[1].startswith("ours")] == [
        ("MotionMAR", "ours, n=1")
    ]
    assert (
        not (out / "appendix_synthetic.md").exists()
        and not (out / "ablation_synthetic.md").exists()
    )
    assert r"$\tau$ 2.75" in (out / "multimodality_synthetic.tex").read_text()
    assert "| multimodality | synthetic |" in (out / "README.md").read_text()


def test_a_multimodality_block_without_draws_is_named(tmp_path, capsys):
    runs = tmp_path / "runs"
    train(runs, data="synthetic")
    record = json.loads(train(runs, data="synthetic", seed=1).read_text())
    write_record({**record, "id": record["id"] + "-bad", "multimodality": {"samples": 2}}, runs)
    tables(tmp_path)
    assert "its multimodality block has no list of draws" in capsys.readouterr().err
