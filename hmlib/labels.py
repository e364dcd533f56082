"""How methods and profiles are shown: their legend names and plot colours.

Plain dictionaries and one string function (nothing imported), so :mod:`hmlib.figures`,
:mod:`hmlib.tables` and :mod:`hmlib.results` all take their names from here without pulling
anything heavy.
"""
from __future__ import annotations

#: legend and table name of each method
METHOD_LABELS: dict[str, str] = {
    "hm-d": "HM-D", "hm-n": "HM-N", "hm-nd": "HM-ND", "metamorph": "MetaMorph", "amorpheus": "Amorpheus",
}
#: human names of the overrides an ablation's profile name carries (``cpu+node_stats=kind``)
OVERRIDE_LABELS: dict[str, str] = {
    "node_stats=kind": "observation statistics shared by cells and bodies",
    "node_stats=cell": "observation statistics per cell, shared by bodies",
    "node_stats=body": "observation statistics per body",
    "precision=fp32": "fp32", "precision=bf16": "bf16",
    "model.pos_std=1.0": "std-1 position embedding",
    "model.mask_empty=False": "empty cells not masked",
    "empty_inputs=paper": "empty cells carry -COM (the paper's inputs)",
    "model.embed_bias=default": "PyTorch's embedding bias init",
    "model.identical_layers=True": "blocks start as copies of the first",
    "model.pos_std=0.02": "position embedding std 0.02",
    "model.embed_bias=zero": "zero embedding bias",
    "model.identical_layers=False": "blocks drawn on their own",
}


def profile_label(name: str) -> str:
    """A legend name for a profile: ``cpu`` stays ``cpu``; an ablation reads ``cpu, <what it
    changes>`` (:data:`OVERRIDE_LABELS`, else the override as written)."""
    base, *overrides = str(name).split("+")
    return ", ".join([base] + [OVERRIDE_LABELS.get(o, o.replace("=", " = ")) for o in overrides])


#: plot colour of each method (the same in every figure)
METHOD_COLORS: dict[str, str] = {
    "hm-d": "#d62728", "hm-n": "#ff7f0e", "hm-nd": "#8c564b", "metamorph": "#1f77b4", "amorpheus": "#2ca02c",
}
