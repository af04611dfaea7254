"""Parity with the release: its own files imported, its own outputs reproduced (to 1e-5).

``../shared/reference/official`` holds checkpoints in the release's layout (random weights, small
sizes) and what the release's code computes from them (README there). The imported mmar modules
run in float32 as the release does: their rounding then follows the release's closely (in float64
the guided logits differ from the release's float32 ones by 1.3e-5, the release's own rounding).
Measured on the 2-core AMD EPYC, 2 threads: VQ-VAE encoder and latent 1.7e-6, decoded 9.5e-7,
teacher-forced logits 3.6e-6, generated logits 3.8e-6 / 4.8e-6 / 6.4e-6 (argmax / soft / top-8
with guidance 1.5), online outputs 1.2e-6 / 1.4e-6 / 6.0e-6 (the release's own batch-1 vs batch-64
outputs differ by up to 5.9e-6), refiner 0.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mmar.eval.protocol import online_predict
from mmar.models.motionmar import MotionMARPredictor
from mmar.official.convert import release_phi
from mmar.official.files import read_release

TOL = dict(rtol=0.0, atol=1e-5)  # the bound, absolute, on values of order 1
SETTINGS = {  # expected.json's inference settings, as mmar decodings
    "argmax": dict(mode="argmax"),
    "soft_s1": dict(mode="soft", tau=2.75),
    "soft_topk8_cfg1.5": dict(mode="soft", tau=1.0, top_k=8, guidance=1.5),
}


@pytest.fixture(scope="module")
def official_dir(shared_dir):
    folder = shared_dir / "reference" / "official"
    if not (folder / "expected.npz").is_file():
        pytest.skip(f"{folder} (official-checkpoint fixtures) not found")
    return folder


@pytest.fixture(scope="module")
def expected(official_dir) -> dict[str, torch.Tensor]:
    with np.load(official_dir / "expected.npz", allow_pickle=False) as arrays:
        return {k: torch.from_numpy(arrays[k]) for k in arrays.files}


@pytest.fixture(scope="module")
def modules(official_dir):
    from mmar.official import convert_release

    return convert_release(read_release(official_dir, "s1"), "s1")


@pytest.fixture(scope="module")
def window(expected):
    return expected["window_motion"].view(1, 20, 22, 6), expected["window_sparse"].view(
        1, 20, 3, 18
    )


def test_release_picks_phi_convs_by_nearest_tick():
    assert [release_phi(k, 3) for k in range(3)] == [0, 2, 3]  # the README's fact
    assert [release_phi(k, 2) for k in range(2)] == [0, 3]
    assert [release_phi(k, 4) for k in range(4)] == [0, 1, 2, 3]


def test_vqvae_encoder_quantizer_and_decoder(modules, expected, window):
    tokenizer, (motion, trackers) = modules["tokenizer"], window
    with torch.no_grad():
        hidden = tokenizer.encoder(motion.flatten(2))
        latent = tokenizer.to_code(hidden)
        out = tokenizer(motion, trackers)
        f_hat = None
        for k, index in enumerate(out.indices):
            assert torch.equal(index, expected[f"vq_indices_s{k}"]), f"scale {k}"
            f_hat = tokenizer.quantizer.add_scale(k, f_hat, tokenizer.quantizer.codes(index))
            torch.testing.assert_close(f_hat.transpose(1, 2), expected[f"vq_fhat_s{k}"], **TOL)
        decoded = tokenizer.decode(expected["vq_fhat_s2"].transpose(1, 2), trackers)
    torch.testing.assert_close(hidden, expected["vq_encoder_hidden"], **TOL)
    torch.testing.assert_close(latent, expected["vq_latent"], **TOL)
    torch.testing.assert_close(out.recon, expected["vq_recon"], **TOL)
    torch.testing.assert_close(out.vq_loss, expected["vq_loss"], rtol=1e-5, atol=0.0)
    torch.testing.assert_close(decoded, expected["vq_decode_of_fhat"], **TOL)


def test_var_teacher_forcing(modules, expected, window):
    tokenizer, man, (_, trackers) = modules["tokenizer"], modules["generator"], window
    with torch.no_grad():
        indices = [expected[f"vq_indices_s{k}"] for k in range(3)]
        inputs = man.teacher_inputs(tokenizer.quantizer, indices)
        control = man.sac(trackers)
        logits = man(trackers, inputs)
    torch.testing.assert_close(inputs, expected["var_tf_input"], **TOL)
    torch.testing.assert_close(control.tokens, expected["var_cond_features"], **TOL)
    torch.testing.assert_close(logits, expected["var_tf_logits"], **TOL)


@pytest.mark.parametrize("setting", SETTINGS)
def test_window_generation(modules, expected, window, setting):
    """Each scale's logits as the head computes them (with guidance: the conditional rows, then
    the unconditional ones, as the release recorded them) and the decoded window."""
    tokenizer, man, (_, trackers) = modules["tokenizer"], modules["generator"], window
    decoding = {"tau": 1.0, "top_k": 0, "guidance": 1.0, **SETTINGS[setting]}
    heads = []
    hook = man.head.register_forward_hook(lambda module, args, out: heads.append(out))
    try:
        with torch.no_grad():
            rollout = man.rollout(trackers, tokenizer.quantizer, **decoding)
            decoded = tokenizer.decode(rollout.f_hat, trackers)
    finally:
        hook.remove()
    assert len(heads) == 3  # one pass per scale (KV cache)
    for k, logits in enumerate(heads):
        torch.testing.assert_close(logits, expected[f"window_ar_{setting}_logits_s{k}"], **TOL)
    torch.testing.assert_close(decoded, expected[f"window_ar_{setting}"], **TOL)


@pytest.mark.parametrize("setting", SETTINGS)
def test_online_protocol(modules, expected, setting):
    predictor = MotionMARPredictor(modules["tokenizer"], modules["generator"], SETTINGS[setting])
    trackers = expected["sparse_joints"]
    with torch.no_grad():
        online = online_predict(predictor, trackers, window=20, batch_windows=64)
    torch.testing.assert_close(online.flatten(1), expected[f"online_{setting}"], **TOL)


@pytest.mark.parametrize("source", ["soft_s1", "argmax"])
def test_refiner(modules, expected, source):
    with torch.no_grad():
        refined = modules["refiner"](expected[f"online_{source}"].view(1, -1, 22, 6))
    torch.testing.assert_close(refined.flatten(2)[0], expected[f"refined_{source}"], **TOL)


def test_imported_sizes_and_parameters(modules, official_dir):
    import json

    sizes = json.loads((official_dir / "expected.json").read_text())["sizes"]
    tok, man, mrn = (modules[n] for n in ("tokenizer", "generator", "refiner"))
    assert (tok.config.codebook_size, tok.config.code_dim, tok.config.width) == (64, 16, 64)
    assert (man.config.depth, man.config.width, man.config.heads) == (2, 128, 2)
    assert (mrn.config.hidden, mrn.config.layers, mrn.config.bidirectional) == (64, 2, True)
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    unused_phi = 16 * 16 * 3 + 16  # qresi_ls.1, never used by 3 scales, is not imported
    assert count(tok) == sizes["n_params"]["vqvae"] - unused_phi
    assert count(man) == sizes["n_params"]["var"]
    assert count(mrn) == sizes["n_params"]["refiner"]
