"""What the fast path's precisions cost in accuracy: the decoded motion and MAN's tokens against
the exact path, and (for a trained model) the published metrics.

For every precision (``fp32`` fast path, ``bf16``, ``int8``) and every online window of the test
sequences: the largest and the mean deviation of the decoded motion (6D values, all 20 frames of
each window) from the exact path's, and the share of token positions whose argmax code is the
exact path's (each path decodes its own rollout: a change at a coarse scale carries into the
finer ones).
With ``--model`` (a run record) the evaluator scores the test split with each precision: MPJPE and
MPJRE beside the exact path's, and their relative change. ``--official`` runs the same comparison
on the release-format fixture (random weights at small sizes; its three inference settings).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from mmar.paths import REPO_ROOT

PRECISIONS = ("fp32", "bf16", "int8")
OFFICIAL = REPO_ROOT.parent / "shared" / "reference" / "official"
OFFICIAL_SETTINGS = {
    "soft_s1": dict(mode="soft", tau=2.75),
    "argmax": dict(mode="argmax"),
    "soft_topk8_cfg1.5": dict(mode="soft", tau=1.0, top_k=8, guidance=1.5),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", help="a run record (results/runs/<id>.json) of a trained model")
    parser.add_argument("--official", type=Path, default=OFFICIAL, help="release-format fixture")
    parser.add_argument("--precisions", nargs="+", choices=PRECISIONS, default=list(PRECISIONS))
    parser.add_argument("--max-sequences", type=int, default=None, help="test sequences scored")
    parser.add_argument("--threads", type=int, default=2)


def rollout(predictor, windows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """MAN's outputs and the decoded windows, as the predictor computes them."""
    d, man, tokenizer = predictor.decoding, predictor.man, predictor.tokenizer
    engine = None if predictor.fast is None else predictor.fast.engine(man)
    decoder = tokenizer if predictor.fast is None else predictor.fast.decoder(tokenizer)
    out = man.rollout(
        windows, tokenizer.quantizer, mode=d.mode, tau=d.tau, top_k=d.top_k, top_p=d.top_p,
        guidance=d.guidance, engine=engine,
    )  # fmt: skip
    return out.outputs, decoder.decode(out.f_hat, windows)


def deviations(predictor, windows: torch.Tensor, precisions, batch: int = 256) -> dict:
    """Per precision: |decoded - exact decoded| (max, mean) and the share of identical argmax
    tokens."""
    chunks = windows.split(batch)
    with torch.inference_mode():
        exact = [rollout(predictor.set_inference(exact=True), chunk) for chunk in chunks]
        result = {}
        for precision in precisions:
            fast = predictor.set_inference(exact=False, precision=precision)
            runs = [rollout(fast, chunk) for chunk in chunks]
            pairs = list(zip(runs, exact, strict=True))
            errors = torch.cat([(a - b).abs().flatten() for (_, a), (_, b) in pairs])
            same = sum((a.argmax(-1) == b.argmax(-1)).sum().item() for (a, _), (b, _) in pairs)
            positions = sum(out.shape[0] * out.shape[1] for out, _ in exact)
            result[precision] = {
                "max_abs_decoded": errors.max().item(),
                "mean_abs_decoded": errors.mean().item(),
                "identical_argmax_share": same / positions,
            }
    predictor.set_inference(exact=True)
    return result


def official(folder: Path, precisions) -> dict:
    import numpy as np

    from mmar.eval.protocol import online_windows
    from mmar.models.motionmar import MotionMARPredictor
    from mmar.official import convert_release
    from mmar.official.files import read_release

    modules = convert_release(read_release(folder, "s1"), "s1")
    with np.load(folder / "expected.npz", allow_pickle=False) as arrays:
        windows = online_windows(torch.from_numpy(arrays["sparse_joints"]), 20).contiguous()
    result = {}
    for setting, decoding in OFFICIAL_SETTINGS.items():
        predictor = MotionMARPredictor(modules["tokenizer"], modules["generator"], decoding)
        result[setting] = deviations(predictor, windows, precisions)
    return result


def trained(record: str, precisions, max_sequences: int | None) -> dict:
    """Deviations on the test split's windows and the evaluator's metrics per precision."""
    import json

    from omegaconf import OmegaConf

    import mmar
    from mmar.data.prepare import prepare
    from mmar.eval.evaluate import Evaluator
    from mmar.eval.protocol import online_windows

    cfg = OmegaConf.create(json.loads(Path(record).read_text())["config"])
    model = mmar.load(record)
    store = prepare(cfg.data, cfg.paths.cache_dir, 1, progress=False)
    test = store.split("test")
    count = len(test) if max_sequences is None else min(max_sequences, len(test))
    sequences = [torch.from_numpy(test.sequence(i)["trackers"]).float() for i in range(count)]
    windows = torch.cat([online_windows(s, model.window) for s in sequences]).contiguous()
    predictor = model.predictor
    result = {"windows": len(windows), "deviations": deviations(predictor, windows, precisions)}
    metrics = {}
    for precision in ("exact", *precisions):
        predictor.set_inference(precision == "exact", "fp32" if precision == "exact" else precision)
        evaluator = Evaluator(
            predictor, model.refiner, protocol="online", window=model.window, fps=model.fps
        )
        scored = evaluator.evaluate(test, max_sequences).metrics
        metrics[precision] = {name: scored[name] for name in ("mpjpe", "mpjre")}
    predictor.set_inference(exact=True)
    for precision in precisions:
        metrics[precision]["relative_change"] = {
            name: metrics[precision][name] / metrics["exact"][name] - 1
            for name in ("mpjpe", "mpjre")
        }
    result["metrics"] = metrics
    result["sequences"] = count
    return result


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    result = {"precisions": args.precisions}
    if args.official and (args.official / "expected.npz").is_file():
        result["official_fixture"] = official(args.official, args.precisions)
    if args.model:
        result["model"] = Path(args.model).name
        result["trained"] = trained(args.model, args.precisions, args.max_sequences)
        within = [
            abs(change) <= 0.01
            for name, m in result["trained"]["metrics"].items()
            if name != "exact"
            for change in m["relative_change"].values()
        ]
        result["ok"] = all(within)  # the bound: MPJPE and MPJRE within 1% of exact
    return result
