"""The vocabulary of ``mmar tables``: settings, metric columns, method labels and the paper tables.

:func:`setting_of` names a record's data, :func:`method_name` / :func:`model_label` its method;
:data:`SPECS` lists the paper tables beside the main comparison (:data:`MAIN`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from mmar.data.protocols import PAPER_SETTINGS

SETTING_LABELS = {
    "s1": "AMASS S1 (head and hand trackers)",
    "s2": "AMASS S2 (head, hands and pelvis)",
    "s3": "AMASS S3",
    "gorp": "GORP (motion-controller subset)",
    "synthetic": "the embedded synthetic motion set",
    "cmu": "CMU BVH mocap retargeted to SMPL (not AMASS's CMU fits)",
}
# CSV column -> (record metric, label with unit), in the paper's order.
COLUMNS = {
    "MPJRE": ("mpjre", "MPJRE [deg]"),
    "MPJPE": ("mpjpe", "MPJPE [cm]"),
    "MPJVE": ("mpjve", "MPJVE [cm/s]"),
    "HandPE": ("hand_pe", "Hand PE [cm]"),
    "UpperPE": ("upper_pe", "Upper PE [cm]"),
    "LowerPE": ("lower_pe", "Lower PE [cm]"),
    "RootPE": ("root_pe", "Root PE [cm]"),
    "Jitter": ("jitter", "Jitter [10^2 m/s^3]"),
    "Params_M": (None, "Params [M]"),
    "GFLOPs": (None, "GFLOPs"),
    "FPS": (None, "FPS"),
}
ABLATIONS = {
    "none": "MotionMAR",
    "no_mrn": "MotionMAR w/o MRN",
    "no_sac": "MotionMAR w/o SAC",
    "no_tmt": "MotionMAR w/o TMT",
    "two_scales": "MotionMAR (Two Scales)",
    "four_scales": "MotionMAR (Four Scales)",
    "spatial": "MotionMAR (Spatial)",
    "causal_gru": "MotionMAR (causal GRU)",
    "continuous_ae": "MotionMAR (continuous AE)",
    "geodesic_loss": "MotionMAR (geodesic loss)",
    "raw_multiscale": "MotionMAR (raw multi-scale)",
}
MODELS = {
    ("sage", "none"): "SAGE",
    ("sage", "sage_tmt"): "SAGE (TMT)",
    ("sage_tmt", "none"): "SAGE (TMT)",
    ("motionmar_appendix", "none"): "MotionMAR (appendix MAN)",
    ("motionmar_appendix", "appendix_man"): "MotionMAR (appendix MAN)",  # sweeps/appendix
    ("motionmar_official", "none"): "MotionMAR (official weights)",  # weights=official
}
# Our methods scored against a paper row of another name: they sit under it, with its Δ.
REPRODUCES = {"MotionMAR (official weights)": "MotionMAR"}
BASELINES = {"mean_pose": "Mean pose"}
NOT_METHODS = {"ground_truth"}  # scores 0 by construction: a check of the protocol, not a method


@dataclass(frozen=True)
class Spec:
    """One paper table: our methods it shows (paper order) and the CSV rows it sits beside."""

    name: str
    title: str
    methods: tuple[str, ...]
    paper: str
    paper_methods: tuple[str, ...] | None = None  # None: every row of the CSV table
    triggers: tuple[str, ...] = ()  # a setting with one of these gets the table; () = non-MotionMAR

    @property
    def wanted(self) -> tuple[str, ...]:
        return self.triggers or tuple(m for m in self.methods if m != "MotionMAR")


def _ablations(*names: str) -> tuple[str, ...]:
    return tuple(ABLATIONS[n] for n in names)


SPECS = (
    Spec("ablation", "Ablation", _ablations("no_mrn", "no_sac", "no_tmt", "none"), "ablation"),
    Spec("scales", "Temporal scales", _ablations("two_scales", "none", "four_scales"), "scales"),
    Spec("spatial", "Spatial hierarchy", _ablations("spatial", "none"), "spatial"),
    Spec("sage_tmt", "SAGE with TMT", ("SAGE", "SAGE (TMT)", "MotionMAR"), "sage_tmt",
         triggers=("SAGE (TMT)",)),
    Spec("appendix", "Appendix variants",
         (*_ablations("causal_gru", "continuous_ae", "geodesic_loss", "raw_multiscale"),
          "MotionMAR (appendix MAN)", "MotionMAR"), "ablation", paper_methods=("MotionMAR",)),
    Spec("efficiency", "Efficiency", ("SAGE", "MotionMAR"), "efficiency",
         triggers=("SAGE", "MotionMAR")),
)  # fmt: skip
MAIN = Spec("main", "Main comparison", (), "")
# Not a paper table (docs/multimodality.md): records with draws (eval.samples >= 2) are in it and
# in no other table, which their published metrics would only repeat.
MULTIMODALITY = Spec(
    "multimodality", "Multimodality: N reconstructions per sequence",
    ("MotionMAR", ABLATIONS["no_tmt"], ABLATIONS["continuous_ae"], "SAGE"), "",
)  # fmt: skip
# column -> (where a draw entry of the record's block holds it, header); "published": the
# record's own metric (its test decoding); jitter is divided by 100 as in the paper's tables
MULTIMODAL_COLUMNS = {
    "MPJPE_test": (("published", "mpjpe"), "MPJPE, test decoding [cm]"),
    "MPJPE_mean": (("metrics", "mpjpe", "mean"), "MPJPE mean [cm]"),
    "MPJPE_best": (("metrics", "mpjpe", "best"), "MPJPE best-of-N [cm]"),
    "LowerPE_mean": (("metrics", "lower_pe", "mean"), "Lower PE mean [cm]"),
    "LowerPE_best": (("metrics", "lower_pe", "best"), "Lower PE best-of-N [cm]"),
    "Jitter_mean": (("metrics", "jitter", "mean"), "Jitter mean [10^2 m/s^3]"),
    "APD_all": (("apd", "all"), "APD [cm]"),
    "APD_lower": (("apd", "lower"), "APD lower [cm]"),
    "APD_hands": (("apd", "hands"), "APD hands [cm]"),
    "APD_root": (("apd", "root"), "APD root [cm]"),
}
TOKENS_LABEL = "Tokens differing [%], coarse → fine"


def draw_label(settings: Mapping) -> str:
    """How a draw entry's reconstructions were drawn, for its row."""
    if settings.get("mode") == "continuous":
        return "regressed latents"
    if "tau" in settings:
        extra = [f"top-k {settings['top_k']}"] if settings.get("top_k") else []
        extra += [f"top-p {settings['top_p']:g}"] if settings.get("top_p", 1.0) < 1 else []
        return ", ".join([f"τ {settings['tau']:g}", *extra])
    if "noise" in settings:
        return f"{settings['noise']} noise, {settings.get('sample_steps', '?')} DDIM steps"
    return ", ".join(f"{k} {v}" for k, v in settings.items()) or "–"


# Only in their own tables: the main comparison of an AMASS setting keeps to the paper's methods.
VARIANTS = {m for spec in SPECS if spec.name != "efficiency" for m in spec.wanted}


def method_name(model: str | None, ablation: str | None) -> str:
    """The table label of (meta.model, meta.ablation); an unknown pair gets a readable one."""
    model, ablation = model or "unknown model", ablation or "none"
    if model == "motionmar" and ablation in ABLATIONS:
        return ABLATIONS[ablation]
    if (model, ablation) in MODELS:
        return MODELS[model, ablation]
    base = ABLATIONS["none"] if model == "motionmar" else MODELS.get((model, "none"), model)
    return base if ablation == "none" else f"{base} [{ablation}]"


def model_label(meta: Mapping) -> str:
    """A trained model's method: its model and ablation, and its recipe when not the release's."""
    method = method_name(meta.get("model"), meta.get("ablation"))
    recipe = meta.get("recipe") or "release"
    return method if recipe == "release" else f"{method} ({recipe} recipe)"


def setting_of(data: Mapping) -> str:
    """s1/s2/s3/gorp for the paper's data; other data apart, synthetic under an AMASS name too."""
    name = data.get("name") or "unknown"
    if data.get("synthetic") or data.get("source") == "synthetic":
        name = f"{name}-synthetic" if name in PAPER_SETTINGS else name
        return f"{name}+pelvis" if _tracks_pelvis(data) else name  # S2-like, kept apart
    return PAPER_SETTINGS.get(name, name)


def _tracks_pelvis(data: Mapping) -> bool:
    tracked = data.get("tracked_joints")
    return isinstance(tracked, list) and 0 in tracked
